//! Puts MuJoCo's folder (MUJOCO_DYNAMIC_LINK_DIR, set by .cargo/config.toml) on the binary's
//! rpath so `fiveshot` runs without LD_LIBRARY_PATH.

fn main() {
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo:rustc-link-arg-bins=-Wl,-rpath,{dir}");
    }
}

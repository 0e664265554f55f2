//! Puts MuJoCo's folder (MUJOCO_DYNAMIC_LINK_DIR, set by .cargo/config.toml) on the binary's
//! rpath so `fiveshot` (and the benches) run without LD_LIBRARY_PATH.

fn main() {
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo:rustc-link-arg-bins=-Wl,-rpath,{dir}");
        // The recorder bench renders frames with the simulator.
        println!("cargo:rustc-link-arg-benches=-Wl,-rpath,{dir}");
    }
}

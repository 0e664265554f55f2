//! Lets this crate's test binaries find libmujoco.so.
//!
//! `.cargo/config.toml` puts `.deps/mujoco` on `LD_LIBRARY_PATH`, but Cargo overwrites that
//! variable with its own search path when it runs tests, so the MuJoCo tests would fail to
//! start with "libmujoco.so...: cannot open shared object file". An rpath on the test binaries
//! points the loader at `MUJOCO_DYNAMIC_LINK_DIR` (which the same config does pass through).

fn main() {
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo:rustc-link-arg-tests=-Wl,-rpath,{dir}");
    }
}

// Patched (PATCHES.md): no `cloud_client.cpp`, no `-DWITH_CLOUD_CLIENT`, no third_party includes,
// compiler warnings off.
fn main() {
    cxx_build::bridge("src/wrapper/rust.rs")
        .include("include")
        .include("src/wrapper")
        .file("src/ruckig/brake.cpp")
        .file("src/ruckig/position_first_step1.cpp")
        .file("src/ruckig/position_first_step2.cpp")
        .file("src/ruckig/position_second_step1.cpp")
        .file("src/ruckig/position_second_step2.cpp")
        .file("src/ruckig/position_third_step1.cpp")
        .file("src/ruckig/position_third_step2.cpp")
        .file("src/ruckig/velocity_second_step1.cpp")
        .file("src/ruckig/velocity_second_step2.cpp")
        .file("src/ruckig/velocity_third_step1.cpp")
        .file("src/ruckig/velocity_third_step2.cpp")
        .std("c++20")
        // Cargo hides a registry crate's C++ warnings; a path crate's would flood every build
        // (GCC 12's -Warray-bounds false positives in std::sort on Ruckig's root sets).
        .warnings(false)
        .compile("ruckig");

    println!("cargo:rerun-if-changed=include/ruckig");
    println!("cargo:rerun-if-changed=src/ruckig");
    println!("cargo:rerun-if-changed=src/wrapper");
}

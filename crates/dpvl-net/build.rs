// Links libtorch (see link_libtorch.rs) and compiles cpp/extras.cpp: the few libtorch calls
// that tch does not bind (CPU autocast, autocast to a dtype other than CUDA's fp16, and the
// fused Adam kernel), against the same libtorch headers and with torch-sys's C++ flags.
include!("link_libtorch.rs");

fn main() {
    let root = link_libtorch();
    println!("cargo:rerun-if-env-changed=LIBTORCH_CXX11_ABI");
    println!("cargo:rerun-if-changed=cpp/extras.cpp");
    let abi = std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".to_owned());
    cc::Build::new()
        .cpp(true)
        .file("cpp/extras.cpp")
        .include(root.join("include"))
        .flag("-std=c++17")
        .flag(format!("-D_GLIBCXX_USE_CXX11_ABI={abi}"))
        .flag("-DGLOG_USE_GLOG_EXPORT")
        .warnings(false)
        .compile("dpvl_libtorch_extras");
    println!(
        "cargo:rustc-link-search=native={}",
        root.join("lib").display()
    );
    println!("cargo:rustc-link-lib=dylib=torch_cpu");
    println!("cargo:rustc-link-lib=dylib=c10");
}

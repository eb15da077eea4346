//! Helpers for the build scripts of packages that produce executables linked to MuJoCo.
//!
//! `scripts/setup.sh` puts `libmujoco.so` in `.deps/mujoco/lib`, and `.cargo/config.toml` points
//! `MUJOCO_DYNAMIC_LINK_DIR` there. Linking is mujoco-rs's job; finding the library at run time is
//! not, so every package with binaries, tests or benches calls [`link_mujoco_rpath`] from its
//! `build.rs`. (Setting `LD_LIBRARY_PATH` through cargo's `[env]` does not work: cargo overrides it.)

/// Emit an rpath to the MuJoCo library folder for every executable of the calling package.
///
/// Panics with the set-up command when the library is missing, so a build before set-up says
/// what to run.
pub fn link_mujoco_rpath() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    let dir = std::env::var("MUJOCO_DYNAMIC_LINK_DIR").unwrap_or_default();
    let lib = std::path::Path::new(&dir).join("libmujoco.so");
    if dir.is_empty() || !lib.exists() {
        panic!(
            "MuJoCo 3.17.0 was not found at '{}': run `scripts/setup.sh` from the repository root first",
            lib.display()
        );
    }
    // Besides the checkout's copy, look where container images and system installs put it.
    println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}:/usr/local/lib/mscv");
}

// Fails the build early, with the set-up command in the message, when MuJoCo has not been
// fetched yet. mujoco-rs fails too, but its message does not say how to get the library.
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    let dir = std::env::var("MUJOCO_DYNAMIC_LINK_DIR").unwrap_or_default();
    let lib = std::path::Path::new(&dir).join("libmujoco.so");
    println!("cargo::rerun-if-changed={}", lib.display());
    if dir.is_empty() || !lib.exists() {
        // a plain message and exit code, not a panic: its backtrace would bury the instruction
        eprintln!(
            "\n\nMuJoCo 3.17.0 was not found at '{}'.\n\
             Run `scripts/setup.sh` from the repository root first: it fetches MuJoCo and the\n\
             Gymnasium model files into .deps/ (once; offline afterwards).\n\n",
            lib.display()
        );
        std::process::exit(1);
    }
}

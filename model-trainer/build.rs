// The binary does not use MuJoCo; the crate tests do (they fill replay with real Hopper
// rollouts through mscv-actor), and test executables need the library's rpath.
fn main() {
    mscv_build::link_mujoco_rpath();
}

fn main() {
    // mscv-envs links MuJoCo; the binary and the tests must find it at run time
    mscv_build::link_mujoco_rpath();
}

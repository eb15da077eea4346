fn main() {
    mscv_build::link_mujoco_rpath();
}

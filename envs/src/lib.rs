//! placeholder
#[cfg(test)]
mod tests {
    #[test]
    fn loads_hopper() {
        let dir = std::env::var("MSCV_ASSETS_DIR").unwrap();
        let m = mujoco_rs::prelude::MjModel::from_xml(format!("{dir}/hopper.xml")).unwrap();
        let mut d = std::sync::Arc::new(m);
        let mut data = mujoco_rs::prelude::MjData::new(d.clone());
        data.step();
        let _ = &mut d;
        println!("ok {}", data.time());
    }
}

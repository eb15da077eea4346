pub mod v1 {
    tonic::include_proto!("mscv.v1");
}

//! Generates the `mscv.v1` messages, clients and servers, and the file descriptor set that the
//! reflection service serves.

use std::path::PathBuf;

const PROTOS: &[&str] = &[
    "mscv/v1/trajectory.proto",
    "mscv/v1/policy.proto",
    "mscv/v1/replay.proto",
    "mscv/v1/model.proto",
];

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // The vendored protoc spares every machine a system package; an explicit PROTOC wins.
    if std::env::var_os("PROTOC").is_none() {
        // SAFETY: build scripts are single-threaded; nothing else reads the environment yet.
        unsafe { std::env::set_var("PROTOC", protoc_bin_vendored::protoc_bin_path()?) };
    }
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out_dir.join("mscv_v1_descriptor.bin"))
        // Weights blobs go to every watching client: `Bytes` shares one buffer instead of copying.
        .bytes(".mscv.v1")
        // a request that does not parse is the caller's error: INVALID_ARGUMENT, not INTERNAL
        .codec_path("crate::codec::StrictCodec")
        .compile_protos(PROTOS, &["."])?;
    Ok(())
}

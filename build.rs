//! Generates the gRPC code and the file descriptor set (for server reflection) from `proto/`.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = [
        "proto/lanet/v1/scene.proto",
        "proto/lanet/v1/predictor.proto",
    ];
    for p in &protos {
        println!("cargo:rerun-if-changed={p}");
    }
    println!("cargo:rerun-if-env-changed=PROTOC");
    // A vendored protoc so that a fresh machine builds; a set PROTOC (e.g. Debian's protobuf-compiler
    // in the Docker build) wins.
    if std::env::var_os("PROTOC").is_none() {
        std::env::set_var("PROTOC", protoc_bin_vendored::protoc_bin_path()?);
    }
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("lanet_v1_descriptor.bin"))
        .compile_protos(&protos, &["proto"])?;
    Ok(())
}

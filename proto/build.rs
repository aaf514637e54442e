//! Compiles `gta.proto` with prost (messages, always) and tonic (the `Link` service, only with
//! the `grpc` feature). `protoc` comes from `protoc-bin-vendored`: no system protoc is needed.

use std::error::Error;

fn main() -> Result<(), Box<dyn Error>> {
    const PROTO: &str = "gta.proto";
    println!("cargo:rerun-if-changed={PROTO}");

    // The vendored protoc is handed to prost directly rather than through `PROTOC`: setting an
    // environment variable is `unsafe` in edition 2024 and the workspace denies unsafe code.
    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    let mut config = tonic_prost_build::Config::new();
    config.protoc_executable(protoc);
    // `Hello` carries the auth token: its `Debug` is written by hand in `wire.rs` and redacts it.
    config.skip_debug([".gta.v1.Hello"]);

    let grpc = std::env::var_os("CARGO_FEATURE_GRPC").is_some();
    // The FileDescriptorSet of gta.proto: the schema of gta's own messages in MCAP recordings
    // (`wire::FILE_DESCRIPTOR_SET`).
    let out_dir = std::path::PathBuf::from(std::env::var_os("OUT_DIR").ok_or("OUT_DIR unset")?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out_dir.join("gta_descriptor_set.bin"))
        .build_client(grpc)
        .build_server(grpc)
        // No `connect` helper: it would need tonic's transport, which the binaries choose.
        .build_transport(false)
        .compile_with_config(config, &[PROTO], &["."])?;
    Ok(())
}

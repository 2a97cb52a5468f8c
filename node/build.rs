//! Generates TensorBoard's event records (docs/observability.md#tensorboard), messages only;
//! protoc comes from protoc-bin-vendored, so no system protoc is needed.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut config = prost_build::Config::new();
    config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?);
    config.compile_protos(&["tensorboard/event.proto"], &["."])?;
    println!("cargo:rerun-if-changed=tensorboard/event.proto");
    Ok(())
}

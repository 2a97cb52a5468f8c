//! Generates the skysep.v1 messages and services; protoc comes from protoc-bin-vendored, so no
//! system protoc is needed.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    let mut config = prost_build::Config::new();
    config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("skysep_v1_descriptor.bin"))
        .compile_with_config(config, &["skysep/v1/skysep.proto"], &["."])?;
    println!("cargo:rerun-if-changed=skysep/v1/skysep.proto");
    Ok(())
}

//! Compiles every proto/rewire/v1/*.proto with protox (pure Rust: no system protoc) and writes
//! the encoded descriptor set next to the generated code for server reflection.

use prost::Message;
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto_root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../proto");
    let package_dir = proto_root.join("rewire/v1");
    println!("cargo:rerun-if-changed={}", package_dir.display());
    let mut protos = Vec::new();
    for entry in std::fs::read_dir(&package_dir)? {
        let name = entry?
            .file_name()
            .into_string()
            .map_err(|_| "non-UTF-8 file name")?;
        if name.ends_with(".proto") {
            println!(
                "cargo:rerun-if-changed={}",
                package_dir.join(&name).display()
            );
            protos.push(format!("rewire/v1/{name}"));
        }
    }
    protos.sort();
    let fds = protox::compile(&protos, [&proto_root])?;
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out_dir.join("rewire_descriptor.bin"), fds.encode_to_vec())?;
    tonic_prost_build::configure().compile_fds(fds)?;
    Ok(())
}

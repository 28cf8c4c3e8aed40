//! Compiles `proto/ctdg.proto` (the contract's messages) without a `protoc` binary: protox
//! parses it into a `FileDescriptorSet`, prost generates the Rust types from that set, and the
//! set itself is kept as the schema data that every written MCAP file embeds. The Foxglove
//! image schema of the frame channels is compiled the same way, for its schema data only (its
//! three fields are decoded by a hand-written prost message, `frames::CompressedImage`).
use std::{env, fs, path::PathBuf};

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto/ctdg.proto");
    println!("cargo:rerun-if-changed=proto/foxglove/CompressedImage.proto");
    let descriptors = protox::Compiler::new(["proto"])?
        .include_source_info(false)
        .include_imports(true)
        .open_file("ctdg.proto")?
        .file_descriptor_set();
    let out = PathBuf::from(env::var("OUT_DIR")?);
    fs::write(out.join("ctdg.fds"), descriptors.encode_to_vec())?;
    prost_build::Config::new().compile_fds(descriptors)?;
    let image = protox::Compiler::new(["proto"])?
        .include_source_info(false)
        .include_imports(true)
        .open_file("foxglove/CompressedImage.proto")?
        .file_descriptor_set();
    fs::write(out.join("foxglove.fds"), image.encode_to_vec())?;
    Ok(())
}

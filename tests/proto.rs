//! The checked-in protobuf code against the checked-in descriptor sets it was generated with
//! (`src/proto/`, made by `tools/proto-gen` from `proto/`). python_train's
//! `tests/test_rust_proto.py` checks the descriptor sets against the `.proto` files with protoc;
//! this test checks the Rust types against the descriptor sets, so none of the three can drift
//! while the build itself needs neither prost-build nor protox.
//!
//! For every message it writes a message with every field set (to values other than the
//! defaults), straight from the descriptor, decodes it with the Rust type, encodes it again and
//! compares field by field: a field missing from the Rust type, or with another number or wire
//! type, changes or loses a value. The field names are compared through the types' `Debug`, and
//! the `#[prost(..)]` attributes (type, label, tag) of the generated source and of the
//! hand-written frame types with the descriptor's.
use std::collections::{BTreeMap, BTreeSet, HashMap};

use ctdg_infer::{dataset::TRANSITION_DESCRIPTORS, frames, frames::FRAME_DESCRIPTORS, proto};
use prost::Message;

/// The part of `google/protobuf/descriptor.proto` this test reads.
#[derive(Clone, PartialEq, Message)]
struct FileDescriptorSet {
    #[prost(message, repeated, tag = "1")]
    file: Vec<FileDescriptorProto>,
}

#[derive(Clone, PartialEq, Message)]
struct FileDescriptorProto {
    #[prost(string, tag = "1")]
    name: String,
    #[prost(string, tag = "2")]
    package: String,
    #[prost(message, repeated, tag = "4")]
    message_type: Vec<DescriptorProto>,
    #[prost(message, repeated, tag = "5")]
    enum_type: Vec<EnumDescriptorProto>,
}

#[derive(Clone, PartialEq, Message)]
struct DescriptorProto {
    #[prost(string, tag = "1")]
    name: String,
    #[prost(message, repeated, tag = "2")]
    field: Vec<FieldDescriptorProto>,
    #[prost(message, repeated, tag = "3")]
    nested_type: Vec<DescriptorProto>,
    #[prost(message, repeated, tag = "4")]
    enum_type: Vec<EnumDescriptorProto>,
}

#[derive(Clone, PartialEq, Message)]
struct FieldDescriptorProto {
    #[prost(string, tag = "1")]
    name: String,
    #[prost(int32, tag = "3")]
    number: i32,
    #[prost(int32, tag = "4")]
    label: i32,
    #[prost(int32, tag = "5")]
    r#type: i32,
    #[prost(string, tag = "6")]
    type_name: String,
    #[prost(int32, optional, tag = "9")]
    oneof_index: Option<i32>,
    #[prost(bool, tag = "17")]
    proto3_optional: bool,
}

#[derive(Clone, PartialEq, Message)]
struct EnumDescriptorProto {
    #[prost(string, tag = "1")]
    name: String,
    #[prost(message, repeated, tag = "2")]
    value: Vec<EnumValueDescriptorProto>,
}

#[derive(Clone, PartialEq, Message)]
struct EnumValueDescriptorProto {
    #[prost(string, tag = "1")]
    name: String,
    #[prost(int32, tag = "2")]
    number: i32,
}

// FieldDescriptorProto.Type and .Label.
const DOUBLE: i32 = 1;
const FLOAT: i32 = 2;
const BOOL: i32 = 8;
const STRING: i32 = 9;
const MESSAGE: i32 = 11;
const BYTES: i32 = 12;
const ENUM: i32 = 14;
const REPEATED: i32 = 3;

/// The wire type of a field type: 0 varint, 1 fixed64, 2 length-delimited, 5 fixed32.
fn wire_type(ty: i32) -> u8 {
    match ty {
        3 | 4 | 5 | 8 | 13 | 14 | 17 | 18 => 0,
        1 | 6 | 16 => 1,
        9 | 11 | 12 => 2,
        2 | 7 | 15 => 5,
        10 => panic!("proto2 groups are not supported by this test"),
        other => panic!("unknown field type {other}"),
    }
}

/// Messages and enums of a descriptor set by full name (`.package.Name`).
struct Schema {
    messages: HashMap<String, DescriptorProto>,
    enums: HashMap<String, EnumDescriptorProto>,
}

impl Schema {
    fn new(set: &FileDescriptorSet) -> Self {
        let mut schema = Schema { messages: HashMap::new(), enums: HashMap::new() };
        for file in &set.file {
            for m in &file.message_type {
                assert!(
                    m.nested_type.is_empty() && m.enum_type.is_empty(),
                    "{}: nested types are not handled by tests/proto.rs: extend it",
                    m.name
                );
                schema.messages.insert(format!(".{}.{}", file.package, m.name), m.clone());
            }
            for e in &file.enum_type {
                schema.enums.insert(format!(".{}.{}", file.package, e.name), e.clone());
            }
        }
        schema
    }

    /// A message with every field set to something other than its default, encoded straight from
    /// the descriptor: two elements for repeated fields (packed for numbers, as proto3 writes them).
    fn full(&self, name: &str, depth: usize) -> Vec<u8> {
        let message = &self.messages[name];
        let mut out = Vec::new();
        for f in &message.field {
            assert!(
                f.oneof_index.is_none() || f.proto3_optional,
                "{name}.{}: oneofs are not handled by tests/proto.rs: extend it",
                f.name
            );
            if f.r#type == MESSAGE && depth > 3 {
                continue;
            }
            let n = f.number as u64;
            let count = if f.label == REPEATED { 2 } else { 1 };
            let wire = wire_type(f.r#type);
            let scalar = |k: u64| -> u64 {
                match f.r#type {
                    DOUBLE => (n as f64 + k as f64 + 0.5).to_bits(),
                    FLOAT => u64::from((n as f32 + k as f32 + 0.5).to_bits()),
                    BOOL => u64::from(k == 0),
                    ENUM => {
                        let e = &self.enums[&f.type_name];
                        let nonzero = e.value.iter().map(|v| v.number).find(|&v| v != 0);
                        let v = nonzero.expect("an enum with a value other than 0");
                        (if k == 0 { v } else { 0 }) as i64 as u64
                    }
                    _ => n + k,
                }
            };
            let put_scalar = |out: &mut Vec<u8>, v: u64| match wire {
                0 => varint(v, out),
                1 => out.extend_from_slice(&v.to_le_bytes()),
                5 => out.extend_from_slice(&(v as u32).to_le_bytes()),
                _ => unreachable!(),
            };
            if wire != 2 && count > 1 {
                let mut packed = Vec::new();
                for k in 0..count {
                    put_scalar(&mut packed, scalar(k));
                }
                key(f.number, 2, &mut out);
                varint(packed.len() as u64, &mut out);
                out.extend_from_slice(&packed);
                continue;
            }
            for k in 0..count {
                key(f.number, wire, &mut out);
                if wire == 2 {
                    let payload = match f.r#type {
                        MESSAGE => self.full(&f.type_name, depth + 1),
                        STRING | BYTES => format!("f{}-{k}", f.number).into_bytes(),
                        _ => unreachable!(),
                    };
                    varint(payload.len() as u64, &mut out);
                    out.extend_from_slice(&payload);
                } else {
                    put_scalar(&mut out, scalar(k));
                }
            }
        }
        out
    }

    /// The fields of an encoded message by number, in order, packed numbers unpacked and messages
    /// parsed in turn: the same for two encodings of the same values, whatever their field order.
    fn canonical(&self, name: &str, mut bytes: &[u8]) -> BTreeMap<u32, Vec<Value>> {
        let fields: HashMap<u32, &FieldDescriptorProto> =
            self.messages[name].field.iter().map(|f| (f.number as u32, f)).collect();
        let mut out: BTreeMap<u32, Vec<Value>> = BTreeMap::new();
        while !bytes.is_empty() {
            let k = read_varint(&mut bytes);
            let (number, wire) = ((k >> 3) as u32, (k & 7) as u8);
            let values = out.entry(number).or_default();
            let payload = |bytes: &mut &[u8]| -> Vec<u8> {
                let len = read_varint(bytes) as usize;
                let (head, tail) = bytes.split_at(len);
                *bytes = tail;
                head.to_vec()
            };
            let f = fields.get(&number);
            match (wire, f) {
                (2, Some(f)) if f.r#type == MESSAGE => {
                    values.push(Value::Message(self.canonical(&f.type_name, &payload(&mut bytes))))
                }
                (2, Some(f)) if wire_type(f.r#type) != 2 => {
                    let packed = payload(&mut bytes);
                    let mut rest = &packed[..];
                    while !rest.is_empty() {
                        values.push(Value::Scalar(read_scalar(wire_type(f.r#type), &mut rest)));
                    }
                }
                (2, _) => values.push(Value::Bytes(payload(&mut bytes))),
                (w, _) => values.push(Value::Scalar(read_scalar(w, &mut bytes))),
            }
        }
        out
    }
}

#[derive(Debug, PartialEq)]
enum Value {
    Scalar(u64),
    Bytes(Vec<u8>),
    Message(BTreeMap<u32, Vec<Value>>),
}

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn key(number: i32, wire: u8, out: &mut Vec<u8>) {
    varint(((number as u64) << 3) | u64::from(wire), out);
}

fn read_varint(bytes: &mut &[u8]) -> u64 {
    let mut v = 0u64;
    for shift in (0..64).step_by(7) {
        let (b, rest) = bytes.split_first().expect("a truncated varint");
        *bytes = rest;
        v |= u64::from(b & 0x7f) << shift;
        if b & 0x80 == 0 {
            return v;
        }
    }
    panic!("a varint longer than 10 bytes")
}

fn read_scalar(wire: u8, bytes: &mut &[u8]) -> u64 {
    let width = match wire {
        0 => return read_varint(bytes),
        1 => 8,
        5 => 4,
        other => panic!("wire type {other}"),
    };
    let (head, tail) = bytes.split_at(width);
    *bytes = tail;
    let mut b = [0u8; 8];
    b[..width].copy_from_slice(head);
    u64::from_le_bytes(b)
}

/// The top-level field names of a message, from its pretty `Debug` (one field a line).
fn debug_fields(pretty: &str) -> BTreeSet<String> {
    pretty
        .lines()
        .filter_map(|line| line.strip_prefix("    "))
        .filter_map(|line| line.split_once(": ").map(|(name, _)| name))
        .filter(|name| name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '#'))
        .map(|name| name.trim_start_matches("r#").to_owned())
        .collect()
}

/// Decodes with a message's Rust type and encodes again: the bytes, and the value's pretty `Debug`.
type Through = fn(&[u8]) -> (Vec<u8>, String);

/// Decodes with the Rust type of a message and encodes again, with that value's pretty `Debug`.
fn through<T: Message + Default + std::fmt::Debug>(bytes: &[u8]) -> (Vec<u8>, String) {
    let m = T::decode(bytes).unwrap_or_else(|e| panic!("{}: {e}", std::any::type_name::<T>()));
    (m.encode_to_vec(), format!("{m:#?}"))
}

/// The Rust type of every message of the checked-in descriptor sets: a new message in a `.proto`
/// file needs a line here.
fn rust_type(name: &str) -> Option<Through> {
    Some(match name {
        ".ctdg.Transition" => through::<proto::Transition>,
        ".ctdg.Outcome" => through::<proto::Outcome>,
        ".foxglove.CompressedImage" => through::<frames::CompressedImage>,
        ".google.protobuf.Timestamp" => through::<frames::Timestamp>,
        _ => return None,
    })
}

fn check_messages(descriptors: &[u8], files: &[&str]) {
    let set = FileDescriptorSet::decode(descriptors).expect("a FileDescriptorSet");
    let names: Vec<&str> = set.file.iter().map(|f| f.name.as_str()).collect();
    assert_eq!(names, files, "the files of the descriptor set");
    let schema = Schema::new(&set);
    let mut checked: Vec<&String> = schema.messages.keys().collect();
    checked.sort();
    for name in checked {
        let run = rust_type(name)
            .unwrap_or_else(|| panic!("{name} has no Rust type in tests/proto.rs: regenerate src/proto, add it"));
        let written = schema.full(name, 0);
        let (rewritten, debug) = run(&written);
        assert_eq!(
            schema.canonical(name, &rewritten),
            schema.canonical(name, &written),
            "{name}: the Rust type loses or changes fields of the descriptor's message (src/proto is \
             stale: run `cargo run --manifest-path tools/proto-gen/Cargo.toml`)"
        );
        let expected: BTreeSet<String> = schema.messages[name].field.iter().map(|f| f.name.clone()).collect();
        assert_eq!(debug_fields(&debug), expected, "{name}: the Rust type's field names\n{debug}");
    }
}

#[test]
fn generated_types_match_the_transition_descriptors() {
    check_messages(TRANSITION_DESCRIPTORS, &["ctdg.proto"]);
}

#[test]
fn frame_types_match_the_frame_descriptors() {
    check_messages(FRAME_DESCRIPTORS, &["google/protobuf/timestamp.proto", "foxglove/CompressedImage.proto"]);
}

/// The `#[prost(..)]` attribute prost-build writes for a field: its type, label and tag.
fn prost_attribute(f: &FieldDescriptorProto) -> String {
    let short = |name: &str| name.rsplit('.').next().unwrap().to_owned();
    let ty = match f.r#type {
        1 => "double".to_owned(),
        2 => "float".to_owned(),
        3 => "int64".to_owned(),
        4 => "uint64".to_owned(),
        5 => "int32".to_owned(),
        6 => "fixed64".to_owned(),
        7 => "fixed32".to_owned(),
        8 => "bool".to_owned(),
        9 => "string".to_owned(),
        11 => "message".to_owned(),
        12 => "bytes = \"vec\"".to_owned(),
        13 => "uint32".to_owned(),
        14 => format!("enumeration = \"{}\"", short(&f.type_name)),
        15 => "sfixed32".to_owned(),
        16 => "sfixed64".to_owned(),
        17 => "sint32".to_owned(),
        18 => "sint64".to_owned(),
        other => panic!("{}: field type {other}", f.name),
    };
    let label = if f.label == REPEATED {
        ", repeated"
    } else if f.r#type == MESSAGE || f.proto3_optional {
        ", optional"
    } else {
        ""
    };
    format!("{ty}{label}, tag = \"{}\"", f.number)
}

/// A source file's `#[prost(..)]` field attributes, by struct (those with none left out).
fn prost_fields(source: &str) -> BTreeMap<String, Vec<(String, String)>> {
    let mut fields: BTreeMap<String, Vec<(String, String)>> = BTreeMap::new();
    let mut current: Option<String> = None;
    let mut attribute: Option<String> = None;
    for line in source.lines().map(str::trim) {
        if let Some(name) = line.strip_prefix("pub struct ").and_then(|l| l.strip_suffix(" {")) {
            current = Some(name.to_owned());
        } else if let Some(a) = line.strip_prefix("#[prost(").and_then(|l| l.strip_suffix(")]")) {
            attribute = Some(a.to_owned());
        } else if let (Some(field), Some(message)) = (line.strip_prefix("pub "), &current) {
            if let Some(a) = attribute.take() {
                let name = field.split(':').next().unwrap().trim_start_matches("r#").to_owned();
                fields.entry(message.clone()).or_default().push((name, a));
            }
        } else if line == "}" {
            current = None;
        }
    }
    fields
}

/// The attributes the messages of a descriptor set need, by message.
fn descriptor_fields(descriptors: &[u8]) -> BTreeMap<String, Vec<(String, String)>> {
    let set = FileDescriptorSet::decode(descriptors).unwrap();
    set.file
        .iter()
        .flat_map(|f| &f.message_type)
        .map(|m| (m.name.clone(), m.field.iter().map(|f| (f.name.clone(), prost_attribute(f))).collect()))
        .collect()
}

/// The generated source itself, field by field: the roundtrip above cannot tell apart types
/// that share a wire encoding (`uint32` and `int32`, `float` and `fixed32`...); the attributes can.
#[test]
fn generated_source_matches_the_transition_descriptors() {
    assert_eq!(
        prost_fields(include_str!("../src/proto/ctdg.rs")),
        descriptor_fields(TRANSITION_DESCRIPTORS),
        "src/proto/ctdg.rs against src/proto/ctdg.fds: run `cargo run --manifest-path tools/proto-gen/Cargo.toml`"
    );
}

/// The frame types are written by hand, not generated: the same check of their attributes, in
/// any order (the types list their fields by tag, `foxglove/CompressedImage.proto` does not).
#[test]
fn frame_source_matches_the_frame_descriptors() {
    let sorted = |mut fields: BTreeMap<String, Vec<(String, String)>>| {
        fields.values_mut().for_each(|f| f.sort());
        fields
    };
    assert_eq!(
        sorted(prost_fields(include_str!("../src/frames.rs"))),
        sorted(descriptor_fields(FRAME_DESCRIPTORS)),
        "the prost types of src/frames.rs against src/proto/foxglove.fds"
    );
}

#[test]
fn generated_enums_match_the_transition_descriptors() {
    let set = FileDescriptorSet::decode(TRANSITION_DESCRIPTORS).unwrap();
    let enums: Vec<&EnumDescriptorProto> = set.file.iter().flat_map(|f| &f.enum_type).collect();
    assert_eq!(
        enums.iter().map(|e| e.name.as_str()).collect::<Vec<_>>(),
        ["Origin"],
        "the enums of ctdg.proto: a new one needs a check here"
    );
    let origin = enums[0];
    for v in &origin.value {
        let rust = proto::Origin::from_str_name(&v.name).unwrap_or_else(|| panic!("Origin has no {}", v.name));
        assert_eq!(rust as i32, v.number, "Origin::{}", v.name);
        assert_eq!(rust.as_str_name(), v.name);
    }
    let numbers: BTreeSet<i32> = origin.value.iter().map(|v| v.number).collect();
    let (lo, hi) = (numbers.first().unwrap() - 4, numbers.last().unwrap() + 4);
    for n in (lo..=hi).filter(|n| !numbers.contains(n)) {
        assert!(proto::Origin::try_from(n).is_err(), "Origin has a value {n} that ctdg.proto lacks");
    }
}

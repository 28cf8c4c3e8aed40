//! The dataset layer: ctdg datasets in MCAP (contract §1), read as a stream and rewritten
//! safely. It knows nothing of models.
//!
//! - [`Source`] holds the bytes: a regular file in place, a pipe copied once into an unnamed
//!   temporary file, so that every pass reads the same bytes.
//! - [`Dataset::open`] checks a file end to end before anything else happens: MCAP magic at
//!   both ends, every record and chunk readable, the `ctdg.dataset` record present and valid,
//!   the `/ctdg/transitions` channel of the right schema, its data a self-contained
//!   `FileDescriptorSet` that defines it (so are the other contract channels'), every message
//!   on either transition channel a `ctdg.Transition` of that channel's `origin`, each frame's
//!   `format` `png`. It also gathers what `inspect` shows.
//! - [`Records`] streams every record of the data section in file order, decompressing chunks
//!   as it goes, so memory is bounded by the largest record, not the file; no length field
//!   is trusted beyond what the file holds, or its chunks declare once decompressed. Then the
//!   schemas and channels that only the summary section holds (a channel with no messages is
//!   written there alone by some writers), so an empty dataset reads and an empty channel is
//!   copied through.
//! - [`OutputFile`] writes a new MCAP to a temporary file beside its destination and renames it
//!   over the destination only in [`OutputFile::commit`]; dropped uncommitted, or on a signal
//!   through [`remove_partials`], it leaves nothing, and the next run removes what a killed
//!   one left. Its bytes are handed to the disk as they are written, so the commit's `fsync`
//!   waits for little more than the last of them. [`write_whole`] writes any small file (a
//!   report) the same way, and [`check_destination`] refuses a path before the work begins.
//!
//! ```no_run
//! use ctdg_infer::dataset::{Dataset, Record};
//!
//! let dataset = Dataset::open("data.mcap".as_ref())?;
//! println!("{} transitions of {}", dataset.transitions, dataset.spec.env);
//! for record in dataset.records()? {
//!     if let Record::Message { channel_id, data, .. } = record? {
//!         if channel_id == dataset.transitions_channel {
//!             let t = ctdg_infer::dataset::decode_transition(&data)?;
//!             assert_eq!(t.next_frame.len(), dataset.spec.state.numeric_dim().unwrap());
//!         }
//!     }
//! }
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
use std::{
    collections::{BTreeMap, HashSet},
    fs::{self, File},
    io::{BufReader, BufWriter, Read},
    os::unix::fs::{FileExt, MetadataExt},
    path::{Path, PathBuf},
    sync::{Arc, Mutex, MutexGuard},
};

use mcap::{
    records::{self, op, MessageHeader},
    sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions},
    McapError,
};
use prost::Message as _;
use serde::Serialize;

use crate::{
    contract::{check_origin, Spec, StateShape, COUNTERFACTUALS_TOPIC, DATASET_RECORD, TRANSITIONS_TOPIC, TRANSITION_SCHEMA},
    error::{Error, Result},
    frames::{self, COUNTERFACTUAL_FRAMES_TOPIC, FRAMES_TOPIC, FRAME_SCHEMA},
    proto,
};

/// The serialized `FileDescriptorSet` of `proto/ctdg.proto`: the schema data of written files.
pub const TRANSITION_DESCRIPTORS: &[u8] = include_bytes!("proto/ctdg.fds");

/// One channel of a dataset, as `inspect` reports it.
#[derive(Debug, Clone, Serialize)]
pub struct ChannelSummary {
    pub id: u16,
    pub topic: String,
    pub schema: String,
    pub message_encoding: String,
    pub messages: u64,
}

/// A checked ctdg dataset file.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub path: PathBuf,
    /// The bytes, read once per pass.
    pub source: Source,
    /// The MCAP header's profile, kept by rewrites.
    pub profile: String,
    /// The `ctdg.dataset` record as written.
    pub record: BTreeMap<String, String>,
    pub spec: Spec,
    /// Channel id of `/ctdg/transitions`.
    pub transitions_channel: u16,
    /// Observed transitions in the file.
    pub transitions: u64,
    /// Channel id of `/ctdg/frames`, the image frames of image states (§1.3).
    pub frames_channel: Option<u16>,
    /// Image states: how far back the transitions name their frames.
    pub frame_reach: Option<FrameReach>,
    pub channels: Vec<ChannelSummary>,
    /// Ids of every schema in the file.
    pub schema_ids: Vec<u16>,
    /// Earliest and latest message `log_time`, nanoseconds.
    pub time_span: Option<(u64, u64)>,
    pub metadata_names: Vec<String>,
    pub attachments: u64,
}

/// How far back the observed transitions of an image dataset name their frames (§1.3): the
/// frames a cache of the most recent ones must hold to assemble every stack and next frame. A
/// writer that puts each frame near the transitions naming it needs a few; one that writes
/// every frame first needs them all.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct FrameReach {
    /// Frames on `/ctdg/frames`.
    pub frames: u64,
    /// The most frames written from one a transition names up to that transition, the named
    /// frame included; 0 where no transition names a frame.
    pub reach: u64,
    /// The observed transition (index) and the frame of that reach.
    pub furthest: Option<(u64, u64)>,
    /// The first observed transition (index) naming a frame not written before it (in its
    /// stack, as its next frame or as a recorded outcome's), and that frame: the file breaks §1.3.
    pub unwritten: Option<(u64, u64)>,
    /// The first frame id written a second time: the file breaks §1.3, whose ids name one frame.
    pub duplicate: Option<u64>,
    /// The first `frame_id` that is not a decimal frame id.
    pub bad_id: Option<String>,
    /// The largest frame id.
    pub max_id: Option<u64>,
}

/// Builds a [`FrameReach`] as the records stream by.
#[derive(Default)]
struct ReachScan {
    /// Each frame's place among the frames written, by id.
    place: std::collections::HashMap<u64, u64>,
    reach: FrameReach,
    /// Why the first bad message on either frame channel is no frame of the contract's: it
    /// does not decode, or its `format` is not `png`.
    bad_frame: Option<String>,
}

impl ReachScan {
    /// A frame message on `topic`, which must decode and be a PNG; the observed frames' ids
    /// are placed.
    fn frame(&mut self, topic: &'static str, data: &[u8]) {
        let observed = topic == FRAMES_TOPIC;
        let decoded = frames::CompressedImage::decode(data);
        if self.bad_frame.is_none() {
            self.bad_frame = match &decoded {
                Err(e) => Some(format!("a message on `{topic}` is not a foxglove.CompressedImage ({e})")),
                Ok(m) if m.format != "png" => Some(format!(
                    "frame `{}` on `{topic}` has `format` `{}`; the contract's frames are `png`",
                    m.frame_id.escape_debug(),
                    m.format.escape_debug()
                )),
                Ok(_) => None,
            };
        }
        if let Ok(message) = decoded {
            if observed {
                match frames::frame_id(&message.frame_id) {
                    Ok(id) => {
                        self.reach.max_id = self.reach.max_id.max(Some(id));
                        if self.place.insert(id, self.reach.frames).is_some() && self.reach.duplicate.is_none() {
                            self.reach.duplicate = Some(id);
                        }
                    }
                    Err(_) if self.reach.bad_id.is_none() => self.reach.bad_id = Some(message.frame_id),
                    Err(_) => {}
                }
            }
        }
        self.reach.frames += u64::from(observed);
    }

    /// An observed transition: where the frames it names were written. Its stack and next
    /// frame set the reach; its recorded outcomes' frames (read by python_train's trainers,
    /// not by `augment`) must only have been written before it.
    fn transition(&mut self, t: &proto::Transition) {
        for &id in t.state_frames.iter().chain(std::iter::once(&t.next_frame_id)) {
            match self.place.get(&id) {
                Some(&place) if self.reach.frames - place > self.reach.reach => {
                    self.reach.reach = self.reach.frames - place;
                    self.reach.furthest = Some((t.index, id));
                }
                Some(_) => {}
                None if self.reach.unwritten.is_none() => self.reach.unwritten = Some((t.index, id)),
                None => {}
            }
        }
        if self.reach.unwritten.is_none() {
            let unwritten = t.counterfactuals.iter().find(|o| !self.place.contains_key(&o.next_frame_id));
            self.reach.unwritten = unwritten.map(|o| (t.index, o.next_frame_id));
        }
    }
}

impl Dataset {
    /// Reads the whole file once to check it (see the module documentation).
    pub fn open(path: &Path) -> Result<Dataset> {
        Dataset::from_source(Source::open(path)?)
    }

    /// Checks `source` as [`Dataset::open`] does.
    pub fn from_source(source: Source) -> Result<Dataset> {
        let path = source.path.clone();
        let path = path.as_path();
        let mut schemas: BTreeMap<u16, SchemaSummary> = BTreeMap::new();
        let mut channels: BTreeMap<u16, ChannelSummary> = BTreeMap::new();
        // Each channel's schema id: schema names need not be unique, ids are.
        let mut schema_of: BTreeMap<u16, u16> = BTreeMap::new();
        let mut record = None;
        let mut metadata_names = Vec::new();
        let mut attachments = 0;
        let mut time_span: Option<(u64, u64)> = None;
        let mut scan = ReachScan::default();
        // Why the first bad message on either transition channel is no transition of its
        // channel's: it does not decode, or its `origin` is the other channel's.
        let mut bad_transition = None;
        let mut transition = proto::Transition::default();
        let mut records = Records::open(&source)?;
        for item in records.by_ref() {
            match item? {
                Record::Schema { header, data } => {
                    let schema = SchemaSummary { name: header.name, encoding: header.encoding, data };
                    // A chunk may repeat a schema record; one of the same id but other contents
                    // would leave the channels naming it ambiguous.
                    if let Some(first) = schemas.get(&header.id).filter(|first| **first != schema) {
                        return Err(Error::Contract(format!(
                            "{}: two schema records of id {} differ (`{}` {}, {} bytes of data; `{}` {}, {} bytes): \
                             an id names one schema",
                            path.display(),
                            header.id,
                            first.name.escape_debug(),
                            first.encoding.escape_debug(),
                            first.data.len(),
                            schema.name.escape_debug(),
                            schema.encoding.escape_debug(),
                            schema.data.len()
                        )));
                    }
                    schemas.insert(header.id, schema);
                }
                Record::Channel(channel) => {
                    if let Some(first) = channels.get(&channel.id).filter(|first| {
                        first.topic != channel.topic
                            || schema_of.get(&channel.id) != Some(&channel.schema_id)
                            || first.message_encoding != channel.message_encoding
                    }) {
                        return Err(Error::Contract(format!(
                            "{}: two channel records of id {} differ (`{}`, schema {}; `{}`, schema {}): an id names \
                             one channel",
                            path.display(),
                            channel.id,
                            first.topic.escape_debug(),
                            schema_of[&channel.id],
                            channel.topic.escape_debug(),
                            channel.schema_id
                        )));
                    }
                    let schema = schemas.get(&channel.schema_id).map(|s| s.name.clone());
                    schema_of.entry(channel.id).or_insert(channel.schema_id);
                    channels.entry(channel.id).or_insert(ChannelSummary {
                        id: channel.id,
                        topic: channel.topic,
                        schema: schema.unwrap_or_default(),
                        message_encoding: channel.message_encoding,
                        messages: 0,
                    });
                }
                Record::Message { channel_id, header, data } => {
                    // The reader already refused messages of unknown channels.
                    if let Some(c) = channels.get_mut(&channel_id) {
                        c.messages += 1;
                        match c.topic.as_str() {
                            FRAMES_TOPIC => scan.frame(FRAMES_TOPIC, &data),
                            COUNTERFACTUAL_FRAMES_TOPIC => scan.frame(COUNTERFACTUAL_FRAMES_TOPIC, &data),
                            topic @ (TRANSITIONS_TOPIC | COUNTERFACTUALS_TOPIC) if bad_transition.is_none() => {
                                bad_transition = match merge_transition(&data, &mut transition) {
                                    Err(e) => Some(format!(
                                        "message {} on `{topic}` (in file order, from 1) is not a ctdg.Transition \
                                         ({e}) ({})",
                                        c.messages,
                                        if topic == TRANSITIONS_TOPIC { "§1.2" } else { "§1.4" }
                                    )),
                                    Ok(()) => check_origin(topic, &transition).err(),
                                };
                                if topic == TRANSITIONS_TOPIC && bad_transition.is_none() {
                                    scan.transition(&transition);
                                }
                            }
                            _ => {}
                        }
                    }
                    let t = header.log_time;
                    time_span = Some(time_span.map_or((t, t), |(a, b)| (a.min(t), b.max(t))));
                }
                Record::Metadata(m) => {
                    if m.name == DATASET_RECORD {
                        if record.is_some() {
                            return Err(Error::Contract(format!(
                                "{}: more than one `{DATASET_RECORD}` metadata record",
                                path.display()
                            )));
                        }
                        record = Some(m.metadata.clone());
                    }
                    metadata_names.push(m.name);
                }
                Record::Attachment { .. } => attachments += 1,
            }
        }
        let record = record.ok_or_else(|| {
            Error::Contract(format!(
                "{}: no `{DATASET_RECORD}` metadata record; this is not a ctdg dataset (contract §1.1)",
                path.display()
            ))
        })?;
        let spec = Spec::from_dataset_record(&record, &format!("{}: `{DATASET_RECORD}`", path.display()))?;
        // One channel per topic of the contract's: the tools read one, so the messages of a
        // second would be copied through unchecked.
        for topic in [TRANSITIONS_TOPIC, COUNTERFACTUALS_TOPIC, FRAMES_TOPIC, COUNTERFACTUAL_FRAMES_TOPIC] {
            let ids: Vec<u16> = channels.values().filter(|c| c.topic == topic).map(|c| c.id).collect();
            if ids.len() > 1 {
                return Err(Error::Contract(format!(
                    "{}: {} channels (ids {ids:?}) are on `{topic}`; a ctdg dataset has one channel per topic (contract §1)",
                    path.display(),
                    ids.len()
                )));
            }
        }
        let find = |topic: &str| channels.values().find(|c| c.topic == topic);
        let transitions = find(TRANSITIONS_TOPIC).ok_or_else(|| {
            Error::Contract(format!("{}: no `{TRANSITIONS_TOPIC}` channel", path.display()))
        })?;
        let ours = [
            (Some(transitions), TRANSITION_SCHEMA),
            (find(COUNTERFACTUALS_TOPIC), TRANSITION_SCHEMA),
            (find(FRAMES_TOPIC), FRAME_SCHEMA),
            (find(COUNTERFACTUAL_FRAMES_TOPIC), FRAME_SCHEMA),
        ];
        for (channel, wanted) in ours.into_iter().filter_map(|(c, w)| Some((c?, w))) {
            let schema = schema_of.get(&channel.id).and_then(|id| schemas.get(id));
            let schema_encoding = schema.map_or("", |s| s.encoding.as_str());
            if channel.schema != wanted || channel.message_encoding != "protobuf" || schema_encoding != "protobuf" {
                return Err(Error::Contract(format!(
                    "{}: channel `{}` has schema `{}` ({schema_encoding}) with message encoding `{}`; \
                     the contract wants schema `{wanted}` (protobuf), message encoding `protobuf`",
                    path.display(),
                    channel.topic,
                    channel.schema,
                    channel.message_encoding
                )));
            }
            if let Err(why) = schema.map_or(Ok(()), |s| check_descriptors(&s.data, wanted)) {
                let section = if wanted == FRAME_SCHEMA { "§1.3" } else { "§1.2" };
                return Err(Error::Contract(format!(
                    "{}: the schema data of channel `{}` is not a self-contained FileDescriptorSet defining \
                     `{wanted}` (contract {section}): {why}",
                    path.display(),
                    channel.topic
                )));
            }
        }
        if let Some(why) = &bad_transition {
            return Err(Error::Contract(format!("{}: {why}", path.display())));
        }
        // Whatever the states, as python_train's reader refuses it too.
        if let Some(why) = &scan.bad_frame {
            return Err(Error::Contract(format!("{}: {why} (§1.3)", path.display())));
        }
        let frame_reach = matches!(spec.state, StateShape::Image { .. }).then_some(scan.reach);
        Ok(Dataset {
            path: path.to_path_buf(),
            source,
            profile: records.profile,
            record,
            spec,
            transitions_channel: transitions.id,
            transitions: transitions.messages,
            frames_channel: find(FRAMES_TOPIC).map(|c| c.id),
            frame_reach,
            channels: channels.into_values().collect(),
            schema_ids: schemas.keys().copied().collect(),
            time_span,
            metadata_names,
            attachments,
        })
    }

    /// The `count` smallest schema ids and channel ids that the file does not use, paired,
    /// for new channels that cannot collide with any record copied through.
    pub fn free_ids(&self, count: usize) -> Result<Vec<(u16, u16)>> {
        let free = |used: Vec<u16>, what: &str| {
            let ids: Vec<u16> = (1..=u16::MAX).filter(|id| !used.contains(id)).take(count).collect();
            if ids.len() < count {
                return Err(Error::Usage(format!(
                    "{}: too few {what} ids are free for {count} new channel(s)",
                    self.path.display()
                )));
            }
            Ok(ids)
        };
        let schemas = free(self.schema_ids.clone(), "schema")?;
        let channels = free(self.channels.iter().map(|c| c.id).collect(), "channel")?;
        Ok(schemas.into_iter().zip(channels).collect())
    }

    /// Streams the file's records again, in order.
    pub fn records(&self) -> Result<Records> {
        Records::open(&self.source)
    }
}

/// A schema record as the file check keeps it.
#[derive(PartialEq)]
struct SchemaSummary {
    name: String,
    encoding: String,
    data: Vec<u8>,
}

/// The parts of a `google.protobuf.FileDescriptorSet` that say which types it defines, which
/// types its fields name, and which files it imports.
#[derive(Clone, PartialEq, prost::Message)]
struct DescriptorSet {
    #[prost(message, repeated, tag = "1")]
    file: Vec<FileDescriptor>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct FileDescriptor {
    #[prost(string, tag = "1")]
    name: String,
    #[prost(string, tag = "2")]
    package: String,
    #[prost(string, repeated, tag = "3")]
    dependency: Vec<String>,
    #[prost(message, repeated, tag = "4")]
    message_type: Vec<MessageDescriptor>,
    #[prost(message, repeated, tag = "5")]
    enum_type: Vec<Named>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct MessageDescriptor {
    #[prost(string, tag = "1")]
    name: String,
    #[prost(message, repeated, tag = "2")]
    field: Vec<FieldDescriptor>,
    #[prost(message, repeated, tag = "3")]
    nested_type: Vec<MessageDescriptor>,
    #[prost(message, repeated, tag = "4")]
    enum_type: Vec<Named>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct FieldDescriptor {
    #[prost(string, tag = "1")]
    name: String,
    #[prost(string, tag = "6")]
    type_name: String,
}

/// An enum's descriptor, of which only the name matters here.
#[derive(Clone, PartialEq, prost::Message)]
struct Named {
    #[prost(string, tag = "1")]
    name: String,
}

/// Why `data` is not the schema data §1.2 asks for: a `FileDescriptorSet` that defines the
/// message `full_name` (`package.Message`), holds every file its files import, and defines
/// every message or enum type its fields name, so that a generic decoder (Foxglove's) reads
/// the messages from the file alone. python_train's `check_schema_data` is the same rule.
fn check_descriptors(data: &[u8], full_name: &str) -> std::result::Result<(), String> {
    if data.is_empty() {
        return Err("it is empty".into());
    }
    let set = DescriptorSet::decode(data).map_err(|e| format!("it does not decode as one ({e})"))?;
    // Every type by its fully qualified name, `.package.Outer.Inner`.
    fn define(scope: &str, messages: &[MessageDescriptor], enums: &[Named], types: &mut HashSet<String>) {
        types.extend(enums.iter().map(|e| format!("{scope}.{}", e.name)));
        for m in messages {
            let name = format!("{scope}.{}", m.name);
            define(&name, &m.nested_type, &m.enum_type, types);
            types.insert(name);
        }
    }
    let mut types = HashSet::new();
    let scopes: Vec<String> =
        set.file.iter().map(|f| if f.package.is_empty() { String::new() } else { format!(".{}", f.package) }).collect();
    for (file, scope) in set.file.iter().zip(&scopes) {
        define(scope, &file.message_type, &file.enum_type, &mut types);
    }
    if !types.contains(&format!(".{full_name}")) {
        return Err(format!("none of its {} file(s) defines `{full_name}`", set.file.len()));
    }
    for file in &set.file {
        if let Some(missing) = file.dependency.iter().find(|d| !set.file.iter().any(|f| &f.name == *d)) {
            return Err(format!("`{}` imports `{missing}`, which it does not hold", file.name));
        }
    }
    // A field's type, fully qualified (a leading dot) or relative to its message, looked up
    // from the innermost scope outwards as protobuf resolves it.
    fn resolves(scope: &str, type_name: &str, types: &HashSet<String>) -> bool {
        if type_name.starts_with('.') {
            return types.contains(type_name);
        }
        let mut scope = scope;
        loop {
            if types.contains(&format!("{scope}.{type_name}")) {
                return true;
            }
            match scope.rfind('.') {
                Some(at) => scope = &scope[..at],
                None => return false,
            }
        }
    }
    fn unresolved(scope: &str, messages: &[MessageDescriptor], types: &HashSet<String>) -> Option<String> {
        messages.iter().find_map(|m| {
            let name = format!("{scope}.{}", m.name);
            let field = m.field.iter().find(|f| !f.type_name.is_empty() && !resolves(&name, &f.type_name, types));
            match field {
                Some(f) => Some(format!(
                    "field `{}.{}` is of type `{}`, which it does not define",
                    &name[1..],
                    f.name,
                    f.type_name
                )),
                None => unresolved(&name, &m.nested_type, types),
            }
        })
    }
    set.file.iter().zip(&scopes).find_map(|(file, scope)| unresolved(scope, &file.message_type, &types)).map_or(Ok(()), Err)
}

/// Decodes one `ctdg.Transition` message.
pub fn decode_transition(data: &[u8]) -> Result<proto::Transition> {
    let mut transition = proto::Transition::default();
    decode_transition_into(data, &mut transition)?;
    Ok(transition)
}

/// Decodes one `ctdg.Transition` message into `transition`, reusing its buffers, those of its
/// recorded outcomes too.
pub fn decode_transition_into(data: &[u8], transition: &mut proto::Transition) -> Result<()> {
    merge_transition(data, transition)
        .map_err(|e| Error::Data(format!("a `{TRANSITIONS_TOPIC}` message is not a ctdg.Transition: {e}")))
}

/// Decodes `data` into `transition` as prost's derived decoder does, but into the outcomes
/// the previous message left (each cleared first): a pass over a file allocates an outcome only
/// where a message has more than the one before it (spares are dropped, not kept).
fn merge_transition(data: &[u8], transition: &mut proto::Transition) -> std::result::Result<(), prost::DecodeError> {
    let outcomes = std::mem::take(&mut transition.counterfactuals);
    transition.clear();
    transition.counterfactuals = outcomes;
    let mut reusing = Reusing { transition, decoded: 0 };
    let merged = reusing.merge(data);
    let decoded = reusing.decoded;
    transition.counterfactuals.truncate(decoded);
    merged
}

/// A transition being decoded by [`merge_transition`].
#[derive(Debug)]
struct Reusing<'a> {
    transition: &'a mut proto::Transition,
    /// Outcomes decoded so far; those after them are the previous message's.
    decoded: usize,
}

impl prost::Message for Reusing<'_> {
    fn merge_field(
        &mut self,
        tag: u32,
        wire_type: prost::encoding::WireType,
        buf: &mut impl prost::bytes::Buf,
        ctx: prost::encoding::DecodeContext,
    ) -> std::result::Result<(), prost::DecodeError> {
        // Field 14, `counterfactuals`, read as the derived `merge_repeated` reads it.
        if tag != 14 {
            return self.transition.merge_field(tag, wire_type, buf, ctx);
        }
        let outcomes = &mut self.transition.counterfactuals;
        if self.decoded == outcomes.len() {
            outcomes.push(proto::Outcome::default());
        }
        let outcome = &mut outcomes[self.decoded];
        outcome.clear();
        self.decoded += 1;
        prost::encoding::message::merge(wire_type, outcome, buf, ctx).map_err(|mut e| {
            e.push("Transition", "counterfactuals");
            e
        })
    }

    // A decoder only (prost's trait has both halves): transitions are encoded as themselves.
    fn encode_raw(&self, _: &mut impl prost::bytes::BufMut) {
        unreachable!("Reusing only decodes")
    }

    fn encoded_len(&self) -> usize {
        unreachable!("Reusing only decodes")
    }

    fn clear(&mut self) {
        self.transition.clear();
        self.decoded = 0;
    }
}

/// A data-section record, owned. Summary and index records are not yielded: a rewritten file
/// gets fresh ones.
#[derive(Debug, Clone, PartialEq)]
pub enum Record {
    Schema { header: records::SchemaHeader, data: Vec<u8> },
    Channel(records::Channel),
    Message { channel_id: u16, header: MessageHeader, data: Vec<u8> },
    Attachment { header: records::AttachmentHeader, data: Vec<u8> },
    Metadata(records::Metadata),
}

/// Where a dataset's bytes come from, opened once and read by position for every pass. A
/// regular file is read in place; anything else (a pipe, `/dev/stdin`) can be read only once,
/// so it is first copied into an unnamed temporary file, which the system deletes with the
/// last handle, whatever ends the process; one that does not start as MCAP does, no further
/// than its first bytes.
#[derive(Debug, Clone)]
pub struct Source {
    path: PathBuf,
    file: Arc<File>,
    len: u64,
    /// The most bytes one record may claim ([`record_limit`]).
    record_limit: usize,
}

impl Source {
    pub fn open(path: &Path) -> Result<Source> {
        let mut file = File::open(path).map_err(Error::io(path))?;
        let meta = file.metadata().map_err(Error::io(path))?;
        if meta.is_dir() {
            return Err(Error::Usage(format!("{} is a directory, not a dataset file", path.display())));
        }
        if meta.is_file() {
            return Ok(Source::new(path, file, meta.len()));
        }
        // A failure to write the copy is the temporary folder's (full, say), not the input's.
        let spooling = |e: std::io::Error| Error::Io {
            path: std::env::temp_dir(),
            error: std::io::Error::new(e.kind(), format!("the temporary copy of the streamed input {}: {e}", path.display())),
        };
        let mut spool = tempfile::tempfile().map_err(spooling)?;
        // The magic first: a stream that is no MCAP (`/dev/zero`) is not copied on.
        let mut magic = [0u8; 8];
        let read = read_up_to(&mut file, &mut magic).map_err(Error::io(path))?;
        std::io::Write::write_all(&mut spool, &magic[..read]).map_err(spooling)?;
        let mut len = read as u64;
        if magic == mcap::MAGIC {
            let mut piece = vec![0u8; READ_PIECE];
            loop {
                let n = match file.read(&mut piece) {
                    Ok(0) => break,
                    Ok(n) => n,
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                    Err(e) => return Err(Error::Io { path: path.to_path_buf(), error: e }),
                };
                std::io::Write::write_all(&mut spool, &piece[..n]).map_err(spooling)?;
                len += n as u64;
            }
        }
        Ok(Source::new(path, spool, len))
    }

    fn new(path: &Path, file: File, len: u64) -> Source {
        let file = Arc::new(file);
        let record_limit = record_limit(&file, len);
        Source { path: path.to_path_buf(), file, len, record_limit }
    }

    /// Whether the bytes start with the MCAP magic.
    pub fn is_mcap(&self) -> Result<bool> {
        let mut magic = [0u8; 8];
        let got = read_up_to(&mut self.reader(), &mut magic).map_err(Error::io(&self.path))?;
        Ok(got == magic.len() && magic == mcap::MAGIC)
    }

    /// A reader of the bytes from the start, independent of any other.
    fn reader(&self) -> impl Read {
        At { file: self.file.clone(), offset: 0, end: self.len }
    }
}

/// Positional reads of a shared file, up to the length it had when opened.
struct At {
    file: Arc<File>,
    offset: u64,
    end: u64,
}

impl Read for At {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let left = usize::try_from(self.end - self.offset).unwrap_or(usize::MAX);
        let want = buf.len().min(left);
        let n = self.file.read_at(&mut buf[..want], self.offset)?;
        self.offset += n as u64;
        Ok(n)
    }
}

/// A seek stops at the length: past it there is nothing to read anyway.
impl std::io::Seek for At {
    fn seek(&mut self, to: std::io::SeekFrom) -> std::io::Result<u64> {
        let target = match to {
            std::io::SeekFrom::Start(at) => Some(at),
            std::io::SeekFrom::Current(by) => self.offset.checked_add_signed(by),
            std::io::SeekFrom::End(by) => self.end.checked_add_signed(by),
        };
        let target = target.ok_or_else(|| std::io::Error::from(std::io::ErrorKind::InvalidInput))?;
        self.offset = target.min(self.end);
        Ok(self.offset)
    }
}

/// The longest record taken from a compressed chunk: a record is held in memory whole, and a
/// chunk may declare any size.
const MAX_RECORD_BYTES: u64 = 1 << 30;

/// The most bytes one record of a file of `len` bytes may claim, as the reader reserves a
/// record's claimed length before reading it: the file's length, or the largest uncompressed
/// size a chunk declares where that is more (a compressed chunk's records may be longer than the
/// file), up to [`MAX_RECORD_BYTES`]. The sizes are read from the chunks' headers, walking the
/// top-level records; a length that leaves the file ends the walk, and the reader reports it.
fn record_limit(file: &Arc<File>, len: u64) -> usize {
    let mut walk = BufReader::with_capacity(8 << 10, At { file: file.clone(), offset: 0, end: len });
    let mut largest = len;
    let mut magic = [0u8; 8];
    if !matches!(read_up_to(&mut walk, &mut magic), Ok(8)) || magic != mcap::MAGIC {
        return usize::try_from(len).unwrap_or(usize::MAX); // not MCAP: no record is read
    }
    // A record's opcode and length, then for a chunk its start and end times and uncompressed size.
    let mut head = [0u8; 9 + 24];
    while let Ok(9) = read_up_to(&mut walk, &mut head[..9]) {
        let (opcode, mut skip) = (head[0], u64::from_le_bytes(head[1..9].try_into().expect("8 bytes")));
        if opcode == op::DATA_END {
            break; // the summary holds no chunks
        }
        if opcode == op::CHUNK && skip >= 24 {
            if !matches!(read_up_to(&mut walk, &mut head[9..]), Ok(24)) {
                break;
            }
            let uncompressed = u64::from_le_bytes(head[25..33].try_into().expect("8 bytes"));
            largest = largest.max(uncompressed.min(MAX_RECORD_BYTES));
            skip -= 24;
        }
        let Ok(skip) = i64::try_from(skip) else { break };
        if walk.seek_relative(skip).is_err() {
            break;
        }
    }
    usize::try_from(largest).unwrap_or(usize::MAX)
}

fn read_up_to(source: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut filled = 0;
    while filled < buf.len() {
        match source.read(&mut buf[filled..]) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(filled)
}

/// The most bytes handed to the MCAP reader at once. The reader asks for a whole record at a
/// time, and a damaged length field can ask for exabytes: its buffer grows only by what was
/// really read.
const READ_PIECE: usize = 1 << 20;

/// Streaming reader of a file's data section (see the module documentation).
pub struct Records {
    path: PathBuf,
    source: Box<dyn Read + Send>,
    reader: LinearReader,
    /// Schemas and channels seen so far, to refuse records that name unknown ones.
    schemas: Vec<u16>,
    channels: Vec<u16>,
    /// Past the data section's end: only schemas and channels not seen yet are handed on.
    in_summary: bool,
    /// The profile of the file's header record, once read.
    pub profile: String,
    /// Message buffers handed back for reuse, so that streaming does not allocate per message.
    spare: Vec<Vec<u8>>,
    done: bool,
}

impl Records {
    pub fn open(source: &Source) -> Result<Records> {
        if !source.is_mcap()? {
            return Err(Error::Mcap {
                path: source.path.clone(),
                why: "not an MCAP file (it does not start with the MCAP magic bytes)".into(),
            });
        }
        let options =
            LinearReaderOptions::default().with_validate_chunk_crcs(true).with_record_length_limit(source.record_limit);
        Ok(Records {
            path: source.path.clone(),
            source: Box::new(BufReader::with_capacity(READ_PIECE, source.reader())),
            reader: LinearReader::new_with_options(options),
            schemas: Vec::new(),
            channels: Vec::new(),
            in_summary: false,
            profile: String::new(),
            spare: Vec::new(),
            done: false,
        })
    }

    fn damaged(&self, why: String) -> Error {
        Error::Mcap { path: self.path.clone(), why }
    }

    fn explain(&self, e: McapError) -> Error {
        match e {
            McapError::UnexpectedEof | McapError::UnexpectedEoc | McapError::BadFooter => self.damaged(
                "truncated MCAP: the file ends in the middle of a record, before its footer \
                 (cut short, or still being written)"
                    .into(),
            ),
            McapError::BadMagic => self.damaged("damaged MCAP: bad magic bytes".into()),
            McapError::RecordTooLarge { opcode, len } => self.damaged(format!(
                "damaged MCAP: a record (opcode 0x{opcode:02x}) claims {len} bytes, more than the file holds, \
                 or any of its chunks once decompressed"
            )),
            McapError::ChunkTooLarge(len) => {
                self.damaged(format!("damaged MCAP: a chunk claims {len} bytes, more than the whole file holds"))
            }
            other => self.damaged(format!("damaged MCAP: {other}")),
        }
    }
}

/// Checks that every length prefix inside a record's body stays inside the body, before the
/// mcap crate parses it: its parsers reserve a string's claimed length before reading it, and
/// slice an attachment by its claimed length. Only the records [`Records`] parses are checked.
/// A map with a key twice is named here too: the crate refuses it without saying where, and
/// a copy could keep only one of its values.
fn check_layout(opcode: u8, body: &[u8]) -> std::result::Result<(), String> {
    struct Fields<'a> {
        body: &'a [u8],
        at: usize,
    }
    impl<'a> Fields<'a> {
        fn take(&mut self, n: u64, what: &str) -> std::result::Result<&'a [u8], String> {
            let left = self.body.len() - self.at;
            if n > left as u64 {
                return Err(format!("its {what} claims {n} bytes where {left} remain"));
            }
            let field = &self.body[self.at..self.at + n as usize];
            self.at += n as usize;
            Ok(field)
        }
        fn fixed(&mut self, n: u64) -> std::result::Result<(), String> {
            self.take(n, "header").map(drop)
        }
        fn prefixed<const N: usize>(&mut self, what: &str) -> std::result::Result<&'a [u8], String> {
            let mut len = [0u8; 8];
            len[..N].copy_from_slice(self.take(N as u64, what)?);
            self.take(u64::from_le_bytes(len), what)
        }
        /// A map of strings, `of` a record's: a u32 byte length, then key and value strings.
        fn map(&mut self, of: &str) -> std::result::Result<(), String> {
            let mut inner = Fields { body: self.prefixed::<4>("map")?, at: 0 };
            let mut keys = HashSet::new();
            while inner.at < inner.body.len() {
                let key = inner.prefixed::<4>("map key")?;
                inner.prefixed::<4>("map value")?;
                if !keys.insert(key) {
                    return Err(format!("{of} has the key `{}` twice", String::from_utf8_lossy(key).escape_debug()));
                }
            }
            Ok(())
        }
    }
    let mut f = Fields { body, at: 0 };
    match opcode {
        op::HEADER => {
            f.prefixed::<4>("profile")?;
            f.prefixed::<4>("library")?;
        }
        op::SCHEMA => {
            f.fixed(2)?;
            f.prefixed::<4>("name")?;
            f.prefixed::<4>("encoding")?;
            f.prefixed::<4>("data")?;
        }
        op::CHANNEL => {
            f.fixed(4)?;
            let topic = String::from_utf8_lossy(f.prefixed::<4>("topic")?).escape_debug().to_string();
            f.prefixed::<4>("message encoding")?;
            f.map(&format!("the metadata of channel `{topic}`"))?;
        }
        op::MESSAGE => f.fixed(22)?,
        op::ATTACHMENT => {
            f.fixed(16)?;
            f.prefixed::<4>("name")?;
            f.prefixed::<4>("media type")?;
            f.prefixed::<8>("data")?;
            f.fixed(4)?;
        }
        op::METADATA => {
            let name = String::from_utf8_lossy(f.prefixed::<4>("name")?).escape_debug().to_string();
            f.map(&format!("metadata record `{name}`"))?;
        }
        op::DATA_END => f.fixed(4)?,
        _ => {}
    }
    Ok(())
}

impl Iterator for Records {
    type Item = Result<Record>;

    fn next(&mut self) -> Option<Result<Record>> {
        if self.done {
            return None;
        }
        let item = self.next_record();
        if !matches!(item, Some(Ok(_))) {
            self.done = true;
        }
        item
    }
}

impl Records {
    fn next_record(&mut self) -> Option<Result<Record>> {
        loop {
            let (opcode, body) = match self.reader.next_event()? {
                Err(e) => return Some(Err(self.explain(e))),
                Ok(LinearReadEvent::ReadRequest(need)) => {
                    if let Err(e) = self.feed(need) {
                        return Some(Err(e));
                    }
                    continue;
                }
                Ok(LinearReadEvent::Record { opcode, data }) => (opcode, data),
            };
            // Indexes, statistics and unknown records are not needed: a rewrite makes its own.
            // The summary section repeats the data section's schemas and channels, and may hold
            // ones it lacks; nothing else of it is read.
            let wanted = if self.in_summary {
                matches!(opcode, op::SCHEMA | op::CHANNEL)
            } else {
                matches!(
                    opcode,
                    op::HEADER | op::SCHEMA | op::CHANNEL | op::MESSAGE | op::ATTACHMENT | op::METADATA | op::DATA_END
                )
            };
            if !wanted {
                continue;
            }
            if let Err(why) = check_layout(opcode, body) {
                let why = format!("damaged MCAP: a record (opcode 0x{opcode:02x}) is malformed: {why}");
                return Some(Err(Error::Mcap { path: self.path.clone(), why }));
            }
            let parsed = match mcap::parse_record(opcode, body) {
                Ok(r) => r,
                Err(e) => return Some(Err(self.explain(e))),
            };
            let item = match parsed {
                records::Record::DataEnd(_) => {
                    // Read to the end, so that a truncated summary or missing end magic is still caught.
                    self.in_summary = true;
                    continue;
                }
                records::Record::Schema { header, .. } if self.in_summary && self.schemas.contains(&header.id) => continue,
                records::Record::Channel(channel) if self.in_summary && self.channels.contains(&channel.id) => continue,
                records::Record::Schema { header, data } => {
                    if header.id == 0 {
                        return Some(Err(self.damaged("damaged MCAP: a schema record has id 0".into())));
                    }
                    self.schemas.push(header.id);
                    Record::Schema { header, data: data.into_owned() }
                }
                records::Record::Channel(channel) => {
                    if channel.schema_id != 0 && !self.schemas.contains(&channel.schema_id) {
                        return Some(Err(self.damaged(format!(
                            "damaged MCAP: channel `{}` names schema {} before any schema record of that id",
                            channel.topic, channel.schema_id
                        ))));
                    }
                    self.channels.push(channel.id);
                    Record::Channel(channel)
                }
                records::Record::Message { header, data } => {
                    if !self.channels.contains(&header.channel_id) {
                        return Some(Err(self.damaged(format!(
                            "damaged MCAP: a message (sequence {}) on channel {} that has no channel record before it",
                            header.sequence, header.channel_id
                        ))));
                    }
                    let mut buffer = self.spare.pop().unwrap_or_default();
                    buffer.clear();
                    buffer.extend_from_slice(&data);
                    Record::Message { channel_id: header.channel_id, header, data: buffer }
                }
                records::Record::Attachment { header, data, .. } => {
                    Record::Attachment { header, data: data.into_owned() }
                }
                records::Record::Metadata(m) => Record::Metadata(m),
                records::Record::Header(h) => {
                    self.profile = h.profile;
                    continue;
                }
                _ => continue,
            };
            return Some(Ok(item));
        }
    }

    /// Hands the reader up to `need` more bytes of the file, [`READ_PIECE`] at most (0 at its end).
    fn feed(&mut self, need: usize) -> Result<()> {
        let read = loop {
            match self.source.read(self.reader.insert(need.min(READ_PIECE))) {
                Ok(n) => break n,
                // `Read` asks for a retry; notifying zero bytes would signal the end instead.
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(Error::Io { path: self.path.clone(), error: e }),
            }
        };
        self.reader.notify_read(read);
        Ok(())
    }

    /// Gives a message buffer back; a later message is read into it.
    pub fn recycle(&mut self, buffer: Vec<u8>) {
        self.spare.push(buffer);
    }
}

/// Temporary files not yet committed (of [`OutputFile`]s and [`write_whole`]), for [`remove_partials`].
static PARTIALS: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

fn partials() -> MutexGuard<'static, Vec<PathBuf>> {
    PARTIALS.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Removes the temporary file of every output of this process not yet committed, and keeps any
/// from being committed afterwards: for a signal handler about to end the process (the
/// binary's, on SIGINT, SIGTERM and SIGHUP). The returned guard must live until the end.
pub fn remove_partials() -> MutexGuard<'static, Vec<PathBuf>> {
    remove_all(partials())
}

/// [`remove_partials`] unless another thread holds the registry (it may be the caller's own):
/// for an allocator that ran out of memory and cannot wait.
pub fn try_remove_partials() -> Option<MutexGuard<'static, Vec<PathBuf>>> {
    PARTIALS.try_lock().ok().map(remove_all)
}

fn remove_all(mut partials: MutexGuard<'static, Vec<PathBuf>>) -> MutexGuard<'static, Vec<PathBuf>> {
    for path in partials.drain(..) {
        let _ = fs::remove_file(path);
    }
    partials
}

/// The temporary name of `destination`: `.NAME.PID.partial`, or `.NAME.PID-K.partial` where
/// another process of the same id (in another PID namespace, sharing the folder) writes the
/// first. python_train's `dataset.open_partial` names its files the same way.
fn partial_name(name: &std::ffi::OsStr, attempt: u32) -> std::ffi::OsString {
    let mut temporary = std::ffi::OsString::from(".");
    temporary.push(name);
    match attempt {
        0 => temporary.push(format!(".{}.partial", std::process::id())),
        k => temporary.push(format!(".{}-{k}.partial", std::process::id())),
    }
    temporary
}

/// Whether `file` is a temporary name of `name` that [`partial_name`] gives, of any process.
fn is_partial_of(file: &std::ffi::OsStr, name: &std::ffi::OsStr) -> bool {
    // Bytes, not text: a name need not be UTF-8.
    let Some(token) = file
        .as_encoded_bytes()
        .strip_prefix(b".")
        .and_then(|f| f.strip_prefix(name.as_encoded_bytes())?.strip_prefix(b".")?.strip_suffix(b".partial"))
    else {
        return false;
    };
    let digits = |s: &[u8]| !s.is_empty() && s.iter().all(u8::is_ascii_digit);
    match token.iter().position(|&b| b == b'-') {
        Some(at) => digits(&token[..at]) && digits(&token[at + 1..]),
        None => digits(token),
    }
}

/// Takes an exclusive `flock` on `file` without waiting: `Ok(false)` where another open file
/// holds one, an error where the file system has no such locks.
fn try_lock(file: &File) -> std::io::Result<bool> {
    use std::os::fd::AsRawFd;
    // SAFETY: flock on a descriptor that `file` keeps open.
    if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } == 0 {
        return Ok(true);
    }
    match std::io::Error::last_os_error() {
        e if e.raw_os_error() == Some(libc::EWOULDBLOCK) => Ok(false),
        e => Err(e),
    }
}

/// Removes the temporary files that earlier runs, since dead, left for `name` in `dir` (a run
/// killed with SIGKILL has no chance to). A writer holds a lock on its temporary file for as
/// long as it writes it, and the kernel drops the lock with the process, so a file whose lock
/// can be taken is stale, whatever id or PID namespace wrote it. A process id would not tell:
/// in a container the tool may be process 1 on every run, and in two containers sharing a
/// folder both at once. A file that is one of `inputs` is kept whatever its name: the run reads
/// it, or has read it, and it is the user's.
fn remove_stale_partials(dir: &Path, name: &std::ffi::OsStr, inputs: &[&Path]) {
    let Ok(entries) = fs::read_dir(dir) else { return };
    let inputs: Vec<(u64, u64)> = inputs.iter().filter_map(|p| fs::metadata(p).ok()).map(|m| (m.dev(), m.ino())).collect();
    for entry in entries.flatten() {
        if !is_partial_of(&entry.file_name(), name) || !entry.file_type().is_ok_and(|t| t.is_file()) {
            continue;
        }
        let path = entry.path();
        // Opened for writing where it may be, as NFS takes an exclusive lock only on such a
        // file; read-only otherwise (a commit killed after giving the file a read-only mode).
        let Ok(file) = fs::OpenOptions::new().write(true).open(&path).or_else(|_| File::open(&path)) else { continue };
        // Where no lock can be taken (a file system without them), nothing is judged stale.
        let input = file.metadata().is_ok_and(|m| inputs.contains(&(m.dev(), m.ino())));
        if !input && try_lock(&file).unwrap_or(false) && same_file(&path, &file) {
            let _ = fs::remove_file(&path);
        }
    }
}

/// Whether `path` still names the file open as `file`.
fn same_file(path: &Path, file: &File) -> bool {
    match (fs::metadata(path), file.metadata()) {
        (Ok(a), Ok(b)) => a.dev() == b.dev() && a.ino() == b.ino(),
        _ => false,
    }
}

/// Temporary names tried for one output: as many writers of one destination at once.
const MAX_PARTIAL_ATTEMPTS: u32 = 64;

/// A file being written under a temporary name beside its destination and registered for
/// [`remove_partials`]: it appears at the destination, whole, only on [`Partial::commit`], and
/// is removed when dropped uncommitted.
struct Partial {
    /// Where the file appears: the path given, or the file a symbolic link there points to.
    destination: PathBuf,
    /// The path given, for messages.
    given: PathBuf,
    temporary: PathBuf,
    /// The permissions of the file being replaced, kept by the replacement.
    replaces: Option<fs::Permissions>,
    /// The temporary file's lock (see [`remove_stale_partials`]), held by this descriptor of
    /// it until the file is renamed or removed: the writer's own may close first.
    _lock: File,
    /// Renamed to its destination: the temporary name is free again, and another writer of this
    /// process (a thread of the Python module) may hold it now.
    committed: bool,
}

/// Where a file written to `given` goes and the permissions it keeps of the one it replaces.
/// Refuses a destination that is one of `inputs` (which must stay readable until the output
/// is complete, and survive a failure), that exists and is not a regular file (a device, a
/// FIFO, a directory: replacing it by a file would destroy it), or whose directory does not
/// exist.
fn resolve(given: &Path, inputs: &[&Path]) -> Result<(PathBuf, Option<fs::Permissions>)> {
    let usage = |why: String| Error::Usage(format!("cannot write {}: {why}", given.display()));
    // `file_name` would drop the slash or the `.`, and the write would fail only at the end.
    let bytes = given.as_os_str().as_encoded_bytes();
    if bytes.ends_with(b"/") || bytes.ends_with(b"/.") || bytes == b"." {
        return Err(usage("a path ending in `/` or `/.` names a directory; choose a file path".into()));
    }
    let (destination, replaces) = match fs::metadata(given) {
        Ok(meta) if !meta.is_file() => {
            return Err(usage(format!(
                "it exists and is {}, not a regular file; choose a file path",
                file_kind(&meta.file_type())
            )))
        }
        Ok(meta) => {
            for input in inputs {
                if fs::metadata(input).is_ok_and(|m| m.dev() == meta.dev() && m.ino() == meta.ino()) {
                    return Err(usage(format!("it is the input {}; choose another path", input.display())));
                }
            }
            // Through a symbolic link, the file it points to is replaced and the link kept.
            let target = fs::canonicalize(given).map_err(Error::io(given))?;
            (target, Some(meta.permissions()))
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            if fs::symlink_metadata(given).is_ok() {
                return Err(usage("it is a symbolic link to a file that does not exist".into()));
            }
            (given.to_path_buf(), None)
        }
        Err(e) => return Err(Error::Io { path: given.to_path_buf(), error: e }),
    };
    if destination.file_name().is_none() {
        return Err(usage("not a file path".into()));
    }
    let dir = directory_of(&destination);
    if !dir.is_dir() {
        return Err(usage(format!("its directory {} does not exist", dir.display())));
    }
    Ok((destination, replaces))
}

/// Refuses a destination that a file could not be written to, or one of `inputs`, as
/// [`OutputFile::create`] and [`write_whole`] would, so that a command can say so before its
/// work rather than after.
pub fn check_destination(given: &Path, inputs: &[&Path]) -> Result<()> {
    resolve(given, inputs).map(drop)
}

impl Partial {
    /// The temporary file for `given` (see [`resolve`]), created, locked for as long as it is
    /// open (see [`remove_stale_partials`]) and registered.
    fn create(given: &Path, inputs: &[&Path]) -> Result<(Partial, File)> {
        let (destination, replaces) = resolve(given, inputs)?;
        let name = destination.file_name().expect("resolve refuses a path without one");
        let io = |e| Error::Io { path: given.to_path_buf(), error: e };
        let mut registry = partials();
        remove_stale_partials(&directory_of(&destination), name, inputs);
        for attempt in 0..MAX_PARTIAL_ATTEMPTS {
            let temporary = destination.with_file_name(partial_name(name, attempt));
            let file = match fs::OpenOptions::new().write(true).create_new(true).open(&temporary) {
                Ok(file) => file,
                // A live writer's: this process's own (another output to the same destination),
                // or one of the same id in another PID namespace.
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(e) => return Err(io(e)),
            };
            // Another run may have opened the new file as stale before the lock was taken, and
            // removed it; a file system without locks leaves the file unlocked, as it leaves
            // every other writer's, and none is removed.
            if !try_lock(&file).unwrap_or(true) || !same_file(&temporary, &file) {
                continue;
            }
            let lock = file.try_clone().map_err(io)?;
            registry.push(temporary.clone());
            let partial = Partial { destination, given: given.to_path_buf(), temporary, replaces, _lock: lock, committed: false };
            return Ok((partial, file));
        }
        Err(io(std::io::Error::other(format!(
            "{MAX_PARTIAL_ATTEMPTS} other writers hold temporary files for it beside it"
        ))))
    }

    /// Makes `file`, written to the temporary path, durable, and renames it to its destination.
    fn commit(mut self, file: File) -> Result<()> {
        if let Some(permissions) = self.replaces.take() {
            file.set_permissions(permissions).map_err(Error::io(&self.given))?;
        }
        file.sync_all().map_err(Error::io(&self.given))?;
        // Under the registry's lock, so that a signal's cleanup sees the file either whole at
        // its destination or still temporary, never half renamed.
        let mut registry = partials();
        if !registry.contains(&self.temporary) {
            return Err(Error::Usage("interrupted: the output was removed".into()));
        }
        fs::rename(&self.temporary, &self.destination).map_err(Error::io(&self.given))?;
        registry.retain(|p| *p != self.temporary);
        self.committed = true;
        drop(registry);
        // The rename itself is durable once the directory is.
        if let Ok(dir) = File::open(directory_of(&self.destination)) {
            let _ = dir.sync_all();
        }
        Ok(())
    }
}

impl Drop for Partial {
    fn drop(&mut self) {
        if self.committed {
            return;
        }
        // Not committed: take the temporary file away.
        let mut registry = partials();
        if let Some(at) = registry.iter().position(|p| *p == self.temporary) {
            registry.remove(at);
            let _ = fs::remove_file(&self.temporary);
        }
    }
}

/// Writes `bytes` to `destination` as [`OutputFile`] writes a dataset: under a temporary name,
/// made durable, then renamed, so that the destination holds the whole file or what it held
/// before; for a small file such as `bench`'s JSON report.
pub fn write_whole(destination: &Path, inputs: &[&Path], bytes: &[u8]) -> Result<()> {
    use std::io::Write as _;
    let (partial, mut file) = Partial::create(destination, inputs)?;
    file.write_all(bytes).map_err(Error::io(destination))?;
    partial.commit(file)
}

/// An MCAP file being written to a temporary path; it appears at its destination only on
/// [`OutputFile::commit`].
pub struct OutputFile {
    /// Declared first, so that it drops first: its descriptor is closed (its own drop may try
    /// to finish the file, harmlessly) before the partial file is taken away.
    writer: Option<mcap::Writer<BufWriter<Writeback>>>,
    partial: Partial,
}

impl OutputFile {
    /// Refuses a destination as [`check_destination`] does, and one of `inputs`.
    pub fn create(destination: &Path, inputs: &[&Path], profile: &str) -> Result<OutputFile> {
        let (partial, file) = Partial::create(destination, inputs)?;
        let mut output = OutputFile { writer: None, partial };
        let writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Lz4))
            .profile(profile)
            .library(concat!("ctdg-infer/", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::with_capacity(WRITEBACK_BYTES as usize, Writeback::new(file)))
            .map_err(|e| output.write_error(e))?;
        output.writer = Some(writer);
        Ok(output)
    }

    /// A write failure, named by the path the user gave.
    fn write_error(&self, e: McapError) -> Error {
        let error = match e {
            McapError::Io(io) => io,
            other => std::io::Error::other(other.to_string()),
        };
        Error::Io { path: self.partial.given.clone(), error }
    }

    fn writer(&mut self) -> &mut mcap::Writer<BufWriter<Writeback>> {
        self.writer.as_mut().expect("writer exists until commit")
    }

    /// Copies a record through: same ids, times, sequence numbers and data bytes; the maps of a
    /// channel or metadata record keep their keys and values, in sorted order (the mcap crate
    /// holds them as a `BTreeMap`).
    pub fn copy(&mut self, record: &Record) -> Result<()> {
        let w = self.writer();
        let result = match record {
            Record::Schema { header, data } => {
                w.add_schema_with_id(header.id, &header.name, &header.encoding, data).map(drop)
            }
            Record::Channel(c) => w
                .add_channel_with_id(c.id, c.schema_id, &c.topic, &c.message_encoding, &c.metadata)
                .map(drop),
            Record::Message { header, data, .. } => w.write_to_known_channel(header, data),
            Record::Attachment { header, data } => w.attach(&mcap::Attachment {
                log_time: header.log_time,
                create_time: header.create_time,
                name: header.name.clone(),
                media_type: header.media_type.clone(),
                data: data.as_slice().into(),
            }),
            Record::Metadata(m) => w.write_metadata(m),
        };
        result.map_err(|e| self.write_error(e))
    }

    /// Adds the contract's transition schema and a channel on `topic`, under ids that no
    /// copied record uses ([`Dataset::free_ids`]).
    pub fn add_transition_channel(&mut self, topic: &str, ids: (u16, u16)) -> Result<()> {
        self.add_channel(topic, TRANSITION_SCHEMA, TRANSITION_DESCRIPTORS, ids)
    }

    /// A protobuf channel of schema `schema` (its `FileDescriptorSet` `descriptors`), with ids
    /// as for [`OutputFile::add_transition_channel`].
    pub fn add_channel(&mut self, topic: &str, schema: &str, descriptors: &[u8], (schema_id, channel_id): (u16, u16)) -> Result<()> {
        let w = self.writer();
        let result = w
            .add_schema_with_id(schema_id, schema, "protobuf", descriptors)
            .and_then(|schema| w.add_channel_with_id(channel_id, schema, topic, "protobuf", &BTreeMap::new()));
        result.map(drop).map_err(|e| self.write_error(e))
    }

    pub fn write_message(&mut self, header: &MessageHeader, data: &[u8]) -> Result<()> {
        let result = self.writer().write_to_known_channel(header, data);
        result.map_err(|e| self.write_error(e))
    }

    pub fn write_metadata(&mut self, name: &str, map: BTreeMap<String, String>) -> Result<()> {
        let result = self.writer().write_metadata(&records::Metadata { name: name.into(), metadata: map });
        result.map_err(|e| self.write_error(e))
    }

    /// Finishes the file, makes it durable, and renames it to its destination.
    pub fn commit(mut self) -> Result<()> {
        let mut writer = self.writer.take().expect("commit runs once");
        if let Err(e) = writer.finish() {
            return Err(self.write_error(e));
        }
        let file = writer
            .into_inner()
            .into_inner()
            .map_err(|e| Error::Io { path: self.partial.given.clone(), error: e.into_error() })?
            .file;
        self.partial.commit(file)
    }
}

/// The output file, whose bytes are handed to the disk as they are written: every
/// [`WRITEBACK_BYTES`] past the last hand-over, their writeback is started without waiting for
/// it (Linux's `sync_file_range`). Otherwise they would all wait in the page cache for the
/// commit's `fsync`, which then does the whole file's writing alone at the end of the run. The
/// `fsync` still makes the file durable; this only starts the writing earlier.
struct Writeback {
    file: File,
    /// Where the next write goes (the mcap writer seeks back to complete a chunk's header).
    at: u64,
    /// The end of what has been written.
    end: u64,
    /// The end of what has been handed over.
    started: u64,
}

/// Bytes written between two hand-overs to the disk: the `BufWriter`'s buffer, so a hand-over
/// follows each of its writes once the run is past the first.
const WRITEBACK_BYTES: u64 = 1 << 20;

impl Writeback {
    fn new(file: File) -> Writeback {
        Writeback { file, at: 0, end: 0, started: 0 }
    }

    fn start_writeback(&mut self) {
        #[cfg(target_os = "linux")]
        {
            use std::os::fd::AsRawFd;
            let (Ok(from), Ok(len)) = (i64::try_from(self.started), i64::try_from(self.end - self.started)) else { return };
            // SAFETY: a plain call on an open descriptor. A failure only leaves the pages to
            // the commit's fsync, which reports any error of the file's writing.
            unsafe { libc::sync_file_range(self.file.as_raw_fd(), from, len, libc::SYNC_FILE_RANGE_WRITE) };
        }
        self.started = self.end;
    }
}

impl std::io::Write for Writeback {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.file.write(buf)?;
        self.at += n as u64;
        self.end = self.end.max(self.at);
        if self.end - self.started >= WRITEBACK_BYTES {
            self.start_writeback();
        }
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

impl std::io::Seek for Writeback {
    fn seek(&mut self, to: std::io::SeekFrom) -> std::io::Result<u64> {
        self.at = self.file.seek(to)?;
        Ok(self.at)
    }
}

/// The directory that the output for the path `given` is written in, as [`OutputFile::create`]
/// writes it: beside the file a symbolic link there points to, or beside `given`.
pub(crate) fn output_directory(given: &Path) -> PathBuf {
    directory_of(&fs::canonicalize(given).unwrap_or_else(|_| given.to_path_buf()))
}

/// The directory of the file `path`.
fn directory_of(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// What a non-regular file is, in words.
fn file_kind(kind: &fs::FileType) -> &'static str {
    use std::os::unix::fs::FileTypeExt;
    if kind.is_dir() {
        "a directory"
    } else if kind.is_char_device() {
        "a character device"
    } else if kind.is_block_device() {
        "a block device"
    } else if kind.is_fifo() {
        "a FIFO"
    } else if kind.is_socket() {
        "a socket"
    } else {
        "something other than a file"
    }
}

/// Encodes a message into a reused buffer.
pub fn encode_into(message: &impl prost::Message, buffer: &mut Vec<u8>) {
    buffer.clear();
    message.encode(buffer).expect("a Vec grows as needed");
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Seek, SeekFrom, Write};

    /// A map with a key twice is refused naming its record and the key.
    #[test]
    fn a_map_with_a_key_twice_names_its_record() {
        let string = |s: &str| [&(s.len() as u32).to_le_bytes()[..], s.as_bytes()].concat();
        let map = |pairs: &[(&str, &str)]| {
            let body: Vec<u8> = pairs.iter().flat_map(|(k, v)| [string(k), string(v)].concat()).collect();
            [&(body.len() as u32).to_le_bytes()[..], &body].concat()
        };
        let metadata = [string("robot.info"), map(&[("z", "1"), ("a", "2"), ("z", "3")])].concat();
        assert_eq!(check_layout(op::METADATA, &metadata).unwrap_err(), "metadata record `robot.info` has the key `z` twice");
        let channel = [&[1, 0, 2, 0][..], &string("/robot"), &string("json"), &map(&[("k", "1"), ("k", "1")])].concat();
        assert_eq!(check_layout(op::CHANNEL, &channel).unwrap_err(), "the metadata of channel `/robot` has the key `k` twice");
        let fine = [string("robot.info"), map(&[("z", "1"), ("a", "2")])].concat();
        assert!(check_layout(op::METADATA, &fine).is_ok());
    }

    #[test]
    fn a_reused_transition_decodes_as_a_new_one() {
        let outcome = |k: u32| proto::Outcome { discrete_action: k, next_frame: vec![k as f32; 1 + k as usize], reward: 0.5, ..Default::default() };
        let messages = [
            proto::Transition { index: 1, state: vec![1.0; 4], noise: vec![0.1], counterfactuals: vec![outcome(2), outcome(1)], ..Default::default() },
            proto::Transition { index: 2, generator: "x".into(), counterfactuals: vec![outcome(3)], ..Default::default() },
            proto::Transition { index: 3, counterfactuals: vec![outcome(0), outcome(4), outcome(1)], ..Default::default() },
            proto::Transition { index: 4, ..Default::default() },
        ];
        let mut reused = proto::Transition::default();
        for message in &messages {
            decode_transition_into(&message.encode_to_vec(), &mut reused).unwrap();
            assert_eq!(&reused, message);
        }
        // A damaged outcome is named as the derived decoder names it.
        let mut bad = messages[0].encode_to_vec();
        bad.extend([0x72, 0x02, 0x28, 0x01]); // an outcome whose `reward` comes as a varint
        let fresh = proto::Transition::decode(bad.as_slice()).unwrap_err().to_string();
        assert_eq!(merge_transition(&bad, &mut reused).unwrap_err().to_string(), fresh);
        assert!(fresh.contains("Outcome.reward: Transition.counterfactuals: invalid wire type"), "{fresh}");
    }

    #[test]
    fn schema_data_defines_its_message_and_holds_what_it_imports() {
        check_descriptors(TRANSITION_DESCRIPTORS, TRANSITION_SCHEMA).unwrap();
        check_descriptors(frames::FRAME_DESCRIPTORS, FRAME_SCHEMA).unwrap();
        // The frame's schema imports the well-known Timestamp; without that file it is not
        // self-contained.
        let mut set = DescriptorSet::decode(frames::FRAME_DESCRIPTORS).unwrap();
        set.file.retain(|f| f.name != "google/protobuf/timestamp.proto");
        let why = check_descriptors(&set.encode_to_vec(), FRAME_SCHEMA).unwrap_err();
        assert!(why.ends_with("imports `google/protobuf/timestamp.proto`, which it does not hold"), "{why}");
        let why = check_descriptors(TRANSITION_DESCRIPTORS, "ctdg.Outcomes").unwrap_err();
        assert!(why.ends_with("defines `ctdg.Outcomes`"), "{why}");
        // A field naming a type the set does not define: ctdg.proto without its Outcome.
        let mut set = DescriptorSet::decode(TRANSITION_DESCRIPTORS).unwrap();
        set.file[0].message_type.retain(|m| m.name != "Outcome");
        let why = check_descriptors(&set.encode_to_vec(), TRANSITION_SCHEMA).unwrap_err();
        assert_eq!(why, "field `ctdg.Transition.counterfactuals` is of type `.ctdg.Outcome`, which it does not define");
        // Relative type names resolve from the field's message outwards, nested types included.
        let relative = DescriptorSet {
            file: vec![FileDescriptor {
                name: "a.proto".into(),
                package: "a.b".into(),
                message_type: vec![MessageDescriptor {
                    name: "M".into(),
                    field: ["N", "b.E", "M.N"].map(|t| FieldDescriptor { name: t.into(), type_name: t.into() }).to_vec(),
                    nested_type: vec![MessageDescriptor { name: "N".into(), ..Default::default() }],
                    ..Default::default()
                }],
                enum_type: vec![Named { name: "E".into() }],
                ..Default::default()
            }],
        };
        check_descriptors(&relative.encode_to_vec(), "a.b.M").unwrap();
    }

    /// Free space is measured where the output is written: beside the file that a symbolic
    /// link given as the output points to, which [`OutputFile::create`] replaces.
    #[test]
    fn the_output_directory_is_the_one_of_the_file_a_link_points_to() {
        let (here, there) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let target = there.path().join("kept.mcap");
        fs::write(&target, b"old").unwrap();
        let link = here.path().join("link.mcap");
        std::os::unix::fs::symlink(&target, &link).unwrap();
        assert_eq!(output_directory(&link), fs::canonicalize(there.path()).unwrap());
        assert_eq!(output_directory(&here.path().join("new.mcap")), here.path());
        assert_eq!(output_directory(Path::new("new.mcap")), Path::new("."));
    }

    /// A whole file replaces the one a link points to, keeps its permissions and the link, and
    /// leaves no temporary file; a destination it cannot write, or an input, is refused before any write.
    #[test]
    fn a_whole_file_replaces_through_a_link_and_keeps_the_permissions() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().unwrap();
        let (target, link) = (dir.path().join("report.json"), dir.path().join("link.json"));
        fs::write(&target, b"old").unwrap();
        fs::set_permissions(&target, fs::Permissions::from_mode(0o640)).unwrap();
        std::os::unix::fs::symlink(&target, &link).unwrap();
        write_whole(&link, &[], b"new").unwrap();
        assert_eq!(fs::read(&target).unwrap(), b"new");
        assert!(fs::symlink_metadata(&link).unwrap().file_type().is_symlink());
        assert_eq!(fs::metadata(&target).unwrap().permissions().mode() & 0o777, 0o640);
        let mut names: Vec<_> = fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        names.sort();
        assert_eq!(names, ["link.json", "report.json"]);
        assert!(matches!(check_destination(dir.path(), &[]), Err(Error::Usage(why)) if why.contains("is a directory")));
        assert!(matches!(write_whole(&dir.path().join("no/report.json"), &[], b""), Err(Error::Usage(why)) if why.contains("does not exist")));
        let missing = dir.path().join("report.json/");
        assert!(matches!(check_destination(&missing, &[]), Err(Error::Usage(why)) if why.contains("ending in `/`")));
        let dotted = dir.path().join("missing.json/.");
        assert!(matches!(check_destination(&dotted, &[]), Err(Error::Usage(why)) if why.contains("or `/.`")));
        let input = dir.path().join("model.onnx");
        fs::write(&input, b"model").unwrap();
        assert!(matches!(write_whole(&input, &[&input], b"report"), Err(Error::Usage(why)) if why.contains("it is the input")));
        assert_eq!(fs::read(&input).unwrap(), b"model");
    }

    /// A seek back (the mcap writer's, to complete a chunk header) rewrites bytes in place and
    /// the next write goes on at the end; the hand-overs follow the end of the file.
    #[test]
    fn writeback_keeps_the_bytes_and_hands_them_over_as_the_file_grows() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out");
        let mut out = Writeback::new(File::create(&path).unwrap());
        let piece = vec![7u8; 64 << 10];
        let mut expected = Vec::new();
        for _ in 0..40 {
            out.write_all(&piece).unwrap();
            expected.extend_from_slice(&piece);
        }
        assert_eq!(out.started, 2 * WRITEBACK_BYTES, "a hand-over at every {WRITEBACK_BYTES} bytes");
        out.seek(SeekFrom::Start(10)).unwrap();
        out.write_all(b"head").unwrap();
        expected[10..14].copy_from_slice(b"head");
        assert_eq!(out.end, expected.len() as u64, "a rewrite inside the file does not move its end");
        out.seek(SeekFrom::End(0)).unwrap();
        out.write_all(&piece[..1000]).unwrap();
        expected.extend_from_slice(&piece[..1000]);
        assert_eq!((out.at, out.end), (expected.len() as u64, expected.len() as u64));
        drop(out);
        assert!(fs::read(&path).unwrap() == expected);
    }

    /// Only the names [`partial_name`] gives for this destination are candidates, so that a
    /// stale-file sweep never touches another destination's temporary file.
    #[test]
    fn partial_names_of_a_destination_are_told_from_others() {
        let name = std::ffi::OsStr::new("out.mcap");
        for attempt in [0, 3] {
            assert!(is_partial_of(&partial_name(name, attempt), name));
        }
        for ours in [".out.mcap.1.partial", ".out.mcap.4242-17.partial"] {
            assert!(is_partial_of(ours.as_ref(), name), "{ours}");
        }
        // Names need not be UTF-8; digits are ASCII ones.
        use std::os::unix::ffi::OsStrExt;
        let odd = std::ffi::OsStr::from_bytes(b"\xff.mcap");
        assert!(is_partial_of(std::ffi::OsStr::from_bytes(b".\xff.mcap.12.partial"), odd));
        assert!(!is_partial_of(".out.mcap.\u{661}\u{662}.partial".as_ref(), name));
        for other in [
            ".out.mcap.x.1.partial",
            ".out.mcap.1.partial.bak",
            "out.mcap.1.partial",
            ".out.mcap..partial",
            ".out.mcap.1-.partial",
            ".out.mcap.-1.partial",
            ".out.mcap.1-2-3.partial",
            ".out.mcapx.1.partial",
        ] {
            assert!(!is_partial_of(other.as_ref(), name), "{other}");
        }
    }

    /// The lock outlives the writer's descriptor, which [`OutputFile`] closes first: a sweep in
    /// between would take a live file for a stale one.
    #[test]
    fn a_partial_stays_locked_until_it_is_renamed_or_removed() {
        let dir = tempfile::tempdir().unwrap();
        let (partial, file) = Partial::create(&dir.path().join("out"), &[]).unwrap();
        let temporary = partial.temporary.clone();
        drop(file);
        let other = fs::OpenOptions::new().write(true).open(&temporary).unwrap();
        assert!(!try_lock(&other).unwrap(), "the temporary file is unlocked before its removal");
        drop(partial);
        assert!(!temporary.exists());
        assert!(try_lock(&other).unwrap());
    }

    /// Once committed, a temporary name is free for the next writer of the same destination in
    /// this process (another thread of the Python module): the committed writer's end must leave
    /// the next one's file and registration alone. Threads writing one destination at once each
    /// succeed, and the destination holds one whole file after every commit.
    #[test]
    fn writers_of_one_destination_on_threads_each_commit_a_whole_file() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        std::thread::scope(|scope| {
            for thread in 0..4u8 {
                let out = &out;
                scope.spawn(move || {
                    let bytes = vec![thread; 256 << 10];
                    for round in 0..40 {
                        write_whole(out, &[], &bytes).unwrap_or_else(|e| panic!("thread {thread}, round {round}: {e}"));
                        let got = fs::read(out).unwrap();
                        assert!(got.len() == bytes.len() && got.iter().all(|&b| b == got[0]), "a partial file at the destination");
                    }
                });
            }
        });
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 1, "temporary files left");
    }
}

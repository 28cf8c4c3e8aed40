//! The dataset layer: ctdg datasets in MCAP (contract §1), read as a stream and rewritten
//! safely. It knows nothing of models.
//!
//! - [`Dataset::open`] checks a file end to end before anything else happens: MCAP magic at
//!   both ends, every record and chunk readable, the `ctdg.dataset` record present and valid,
//!   the `/ctdg/transitions` channel of the right schema. It also gathers what `inspect` shows.
//! - [`Records`] streams every record of the data section in file order, decompressing chunks
//!   as it goes, so memory is bounded by the largest chunk, not the file.
//! - [`Output`] writes a new MCAP to a temporary file beside its destination and renames it
//!   over the destination only in [`Output::commit`]; dropped uncommitted, it leaves nothing.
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
//!             assert_eq!(t.next_frame.len(), dataset.spec.state_dim.unwrap());
//!         }
//!     }
//! }
//! # Ok::<(), ctdg_infer::Error>(())
//! ```
use std::{
    collections::BTreeMap,
    fs::{self, File},
    io::{BufReader, BufWriter, Read},
    path::{Path, PathBuf},
};

use mcap::{
    records::{self, MessageHeader},
    sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions},
    McapError,
};
use prost::Message as _;
use serde::Serialize;

use crate::{
    contract::{Spec, COUNTERFACTUALS_TOPIC, DATASET_RECORD, TRANSITIONS_TOPIC, TRANSITION_SCHEMA},
    error::{Error, Result},
    proto,
};

/// The serialized `FileDescriptorSet` of `proto/ctdg.proto`: the schema data of written files.
pub const TRANSITION_DESCRIPTORS: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/ctdg.fds"));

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
    /// The MCAP header's profile, kept by rewrites.
    pub profile: String,
    /// The `ctdg.dataset` record as written.
    pub record: BTreeMap<String, String>,
    pub spec: Spec,
    /// Channel id of `/ctdg/transitions`.
    pub transitions_channel: u16,
    /// Observed transitions in the file.
    pub transitions: u64,
    /// Channel id of `/ctdg/counterfactuals`, if the file is already augmented.
    pub counterfactuals_channel: Option<u16>,
    pub channels: Vec<ChannelSummary>,
    /// Ids of every schema in the file.
    pub schema_ids: Vec<u16>,
    /// Earliest and latest message `log_time`, nanoseconds.
    pub time_span: Option<(u64, u64)>,
    pub metadata_names: Vec<String>,
    pub attachments: u64,
}

impl Dataset {
    /// Reads the whole file once to check it (see the module documentation).
    pub fn open(path: &Path) -> Result<Dataset> {
        let mut schemas: BTreeMap<u16, (String, String)> = BTreeMap::new();
        let mut channels: BTreeMap<u16, ChannelSummary> = BTreeMap::new();
        let mut record = None;
        let mut metadata_names = Vec::new();
        let mut attachments = 0;
        let mut time_span: Option<(u64, u64)> = None;
        let mut records = Records::open(path)?;
        for item in records.by_ref() {
            match item? {
                Record::Schema { header, .. } => {
                    schemas.insert(header.id, (header.name, header.encoding));
                }
                Record::Channel(channel) => {
                    let schema = schemas.get(&channel.schema_id).map(|s| s.0.clone());
                    channels.entry(channel.id).or_insert(ChannelSummary {
                        id: channel.id,
                        topic: channel.topic,
                        schema: schema.unwrap_or_default(),
                        message_encoding: channel.message_encoding,
                        messages: 0,
                    });
                }
                Record::Message { channel_id, header, .. } => {
                    // The reader already refused messages of unknown channels.
                    if let Some(c) = channels.get_mut(&channel_id) {
                        c.messages += 1;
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
        let spec = Spec::from_map(&record, "", &format!("{}: `{DATASET_RECORD}`", path.display()))?;
        let find = |topic: &str| channels.values().find(|c| c.topic == topic);
        let transitions = find(TRANSITIONS_TOPIC).ok_or_else(|| {
            Error::Contract(format!("{}: no `{TRANSITIONS_TOPIC}` channel", path.display()))
        })?;
        for channel in [Some(transitions), find(COUNTERFACTUALS_TOPIC)].into_iter().flatten() {
            let schema_encoding = channel_schema_encoding(&channels, &schemas, channel.id);
            if channel.schema != TRANSITION_SCHEMA
                || channel.message_encoding != "protobuf"
                || schema_encoding != "protobuf"
            {
                return Err(Error::Contract(format!(
                    "{}: channel `{}` has schema `{}` ({schema_encoding}) with message encoding `{}`; \
                     the contract wants schema `{TRANSITION_SCHEMA}` (protobuf), message encoding `protobuf`",
                    path.display(),
                    channel.topic,
                    channel.schema,
                    channel.message_encoding
                )));
            }
        }
        Ok(Dataset {
            path: path.to_path_buf(),
            profile: records.profile,
            record,
            spec,
            transitions_channel: transitions.id,
            transitions: transitions.messages,
            counterfactuals_channel: find(COUNTERFACTUALS_TOPIC).map(|c| c.id),
            channels: channels.into_values().collect(),
            schema_ids: schemas.keys().copied().collect(),
            time_span,
            metadata_names,
            attachments,
        })
    }

    /// The smallest schema id and channel id that the file does not use, for a new channel
    /// that cannot collide with any record copied through.
    pub fn free_ids(&self) -> (u16, u16) {
        let free = |used: Vec<u16>| (1..=u16::MAX).find(|id| !used.contains(id)).expect("fewer than 65535 ids in use");
        (free(self.schema_ids.clone()), free(self.channels.iter().map(|c| c.id).collect()))
    }

    /// Streams the file's records again, in order.
    pub fn records(&self) -> Result<Records> {
        Records::open(&self.path)
    }
}

fn channel_schema_encoding(
    channels: &BTreeMap<u16, ChannelSummary>,
    schemas: &BTreeMap<u16, (String, String)>,
    id: u16,
) -> String {
    channels
        .get(&id)
        .and_then(|c| schemas.values().find(|(name, _)| *name == c.schema))
        .map(|(_, encoding)| encoding.clone())
        .unwrap_or_default()
}

/// Decodes one `ctdg.Transition` message.
pub fn decode_transition(data: &[u8]) -> Result<proto::Transition> {
    let mut transition = proto::Transition::default();
    decode_transition_into(data, &mut transition)?;
    Ok(transition)
}

/// Decodes one `ctdg.Transition` message into `transition`, reusing its buffers.
pub fn decode_transition_into(data: &[u8], transition: &mut proto::Transition) -> Result<()> {
    transition.clear();
    transition
        .merge(data)
        .map_err(|e| Error::Data(format!("a `{TRANSITIONS_TOPIC}` message is not a ctdg.Transition: {e}")))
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

/// Streaming reader of a file's data section (see the module documentation).
pub struct Records {
    path: PathBuf,
    file: BufReader<File>,
    reader: LinearReader,
    /// Schemas and channels seen so far, to refuse records that name unknown ones.
    schemas: Vec<u16>,
    channels: Vec<u16>,
    /// The profile of the file's header record, once read.
    pub profile: String,
    /// Message buffers handed back for reuse, so that streaming does not allocate per message.
    spare: Vec<Vec<u8>>,
    done: bool,
}

impl Records {
    pub fn open(path: &Path) -> Result<Records> {
        let mut file = File::open(path).map_err(Error::io(path))?;
        let mut magic = [0u8; 8];
        let got = read_up_to(&mut file, &mut magic).map_err(Error::io(path))?;
        if got < magic.len() || magic != mcap::MAGIC {
            return Err(Error::Mcap {
                path: path.to_path_buf(),
                why: "not an MCAP file (it does not start with the MCAP magic bytes)".into(),
            });
        }
        let file = BufReader::with_capacity(1 << 20, File::open(path).map_err(Error::io(path))?);
        let options = LinearReaderOptions::default().with_validate_chunk_crcs(true);
        Ok(Records {
            path: path.to_path_buf(),
            file,
            reader: LinearReader::new_with_options(options),
            schemas: Vec::new(),
            channels: Vec::new(),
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
            other => self.damaged(format!("damaged MCAP: {other}")),
        }
    }
}

fn read_up_to(file: &mut File, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut filled = 0;
    while filled < buf.len() {
        match file.read(&mut buf[filled..])? {
            0 => break,
            n => filled += n,
        }
    }
    Ok(filled)
}

impl Iterator for Records {
    type Item = Result<Record>;

    fn next(&mut self) -> Option<Result<Record>> {
        if self.done {
            return None;
        }
        loop {
            let event = match self.reader.next_event() {
                None => {
                    self.done = true;
                    return None;
                }
                Some(Err(e)) => {
                    self.done = true;
                    return Some(Err(self.explain(e)));
                }
                Some(Ok(event)) => event,
            };
            let (opcode, body) = match event {
                LinearReadEvent::ReadRequest(need) => {
                    if let Err(e) = self.feed(need) {
                        self.done = true;
                        return Some(Err(e));
                    }
                    continue;
                }
                LinearReadEvent::Record { opcode, data } => (opcode, data),
            };
            let parsed = match mcap::parse_record(opcode, body) {
                Ok(r) => r,
                Err(e) => {
                    self.done = true;
                    return Some(Err(self.explain(e)));
                }
            };
            let item = match parsed {
                records::Record::DataEnd(_) => {
                    // What follows is the summary section: copies and indexes of what was read.
                    // Drain it so that a truncated summary or missing end magic is still caught.
                    self.done = true;
                    return self.drain_summary().err().map(Err);
                }
                records::Record::Schema { header, data } => {
                    if header.id == 0 {
                        self.done = true;
                        return Some(Err(self.damaged("damaged MCAP: a schema record has id 0".into())));
                    }
                    self.schemas.push(header.id);
                    Record::Schema { header, data: data.into_owned() }
                }
                records::Record::Channel(channel) => {
                    if channel.schema_id != 0 && !self.schemas.contains(&channel.schema_id) {
                        self.done = true;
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
                        self.done = true;
                        return Some(Err(self.damaged(format!(
                            "damaged MCAP: message {} on channel {} that has no channel record before it",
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
                // indexes, statistics, chunks (already flattened) and unknown records.
                _ => continue,
            };
            return Some(Ok(item));
        }
    }
}

impl Records {
    /// Hands the reader up to `need` more bytes of the file (0 at its end).
    fn feed(&mut self, need: usize) -> Result<()> {
        let read = loop {
            match self.file.read(self.reader.insert(need)) {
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

    fn drain_summary(&mut self) -> Result<()> {
        loop {
            match self.reader.next_event() {
                None => return Ok(()),
                Some(Err(e)) => return Err(self.explain(e)),
                Some(Ok(LinearReadEvent::ReadRequest(need))) => self.feed(need)?,
                Some(Ok(LinearReadEvent::Record { .. })) => {}
            }
        }
    }
}

/// An MCAP file being written to a temporary path; it appears at its destination only on
/// [`Output::commit`].
pub struct Output {
    destination: PathBuf,
    temporary: PathBuf,
    writer: Option<mcap::Writer<BufWriter<File>>>,
}

impl Output {
    /// Refuses a destination that is the input itself: the input must stay readable until the
    /// output is complete, and must survive a failure.
    pub fn create(destination: &Path, input: &Path, profile: &str) -> Result<Output> {
        if let (Ok(a), Ok(b)) = (fs::canonicalize(destination), fs::canonicalize(input)) {
            if a == b {
                return Err(Error::Usage(format!(
                    "the output {} is the input file; choose another path with -o",
                    destination.display()
                )));
            }
        }
        let name = destination
            .file_name()
            .ok_or_else(|| Error::Usage(format!("{} is not a file path", destination.display())))?;
        let mut temporary_name = std::ffi::OsString::from(".");
        temporary_name.push(name);
        temporary_name.push(format!(".{}.partial", std::process::id()));
        let temporary = destination.with_file_name(temporary_name);
        let file = File::create(&temporary).map_err(Error::io(&temporary))?;
        let mut output = Output { destination: destination.to_path_buf(), temporary, writer: None };
        let writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Lz4))
            .profile(profile)
            .library(concat!("ctdg-infer/", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::with_capacity(1 << 20, file))
            .map_err(|e| output.write_error(e))?;
        output.writer = Some(writer);
        Ok(output)
    }

    fn write_error(&self, e: McapError) -> Error {
        let why = match e {
            McapError::Io(io) => io.to_string(),
            other => other.to_string(),
        };
        Error::Io { path: self.temporary.clone(), error: std::io::Error::other(why) }
    }

    fn writer(&mut self) -> &mut mcap::Writer<BufWriter<File>> {
        self.writer.as_mut().expect("writer exists until commit")
    }

    /// Copies a record through unchanged: same ids, times, sequence numbers and bytes.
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
    pub fn add_transition_channel(&mut self, topic: &str, (schema_id, channel_id): (u16, u16)) -> Result<()> {
        let w = self.writer();
        let result = w
            .add_schema_with_id(schema_id, TRANSITION_SCHEMA, "protobuf", TRANSITION_DESCRIPTORS)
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
            .map_err(|e| Error::Io { path: self.temporary.clone(), error: e.into_error() })?;
        file.sync_all().map_err(Error::io(&self.temporary))?;
        fs::rename(&self.temporary, &self.destination).map_err(Error::io(&self.destination))?;
        Ok(())
    }
}

impl Drop for Output {
    fn drop(&mut self) {
        // Not committed: take the partial file away. The writer is dropped first so its
        // descriptor is closed; its own drop may try to finish the file, harmlessly.
        if self.writer.take().is_some() || self.temporary.exists() {
            let _ = fs::remove_file(&self.temporary);
        }
    }
}

/// Encodes a message into a reused buffer.
pub fn encode_into(message: &impl prost::Message, buffer: &mut Vec<u8>) {
    buffer.clear();
    message.encode(buffer).expect("a Vec grows as needed");
}


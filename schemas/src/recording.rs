//! The recording contract: MCAP with profile `ros2`, schemas `ros2msg`, messages `cdr`, zstd
//! chunks and message indexes, so Foxglove, `rosbags`, `ros2 bag` and the `mcap` tools read it.
//!
//! ```no_run
//! use echoloc_schemas::{recording::{Recording, RecordingOptions}, topic, SensorFrame};
//! let mut w = RecordingOptions::new().create("run.mcap")?;
//! let sensors = w.channel(&topic::sensors())?;
//! w.write(sensors, &SensorFrame::default())?;
//! w.finish()?;
//! let frames: Vec<SensorFrame> = Recording::open("run.mcap")?.read(&topic::sensors())?;
//! # Ok::<(), echoloc_schemas::recording::RecordingError>(())
//! ```

use crate::msg::Message;
use crate::topic::Topic;
use mcap::read::Options as ReadOptions;
use mcap::records::{MessageHeader, Metadata};
use mcap::{Compression, McapError, Summary, WriteOptions};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// CDR encapsulation header: representation CDR_LE, options 0.
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];
/// MCAP profile of every recording.
pub const PROFILE: &str = "ros2";
/// Default uncompressed chunk size, bytes.
pub const DEFAULT_CHUNK_SIZE: u64 = 1 << 20;
/// The longest record a reader accepts inside a chunk, bytes (a writer closes a chunk past its
/// chunk size, so a record is far smaller): a damaged length field beyond it is an error, not a
/// reservation of that much memory.
pub const MAX_CHUNK_BYTES: u64 = 1 << 28;

/// A channel as the messages need it.
struct ChannelInfo {
    topic: String,
    schema: Option<String>,
    message_encoding: String,
}

/// One message of a recording with its channel.
struct RawMessage {
    channel: std::sync::Arc<ChannelInfo>,
    log_time: u64,
    data: Vec<u8>,
}

/// The messages of a recording's data section, in file order (see `Recording::stream`).
struct Messages<'a> {
    buf: &'a [u8],
    reader: mcap::sans_io::LinearReader,
    schemas: HashMap<u16, String>,
    channels: HashMap<u16, std::sync::Arc<ChannelInfo>>,
    done: bool,
}

impl Iterator for Messages<'_> {
    type Item = Result<RawMessage, McapError>;

    fn next(&mut self) -> Option<Self::Item> {
        use mcap::records::Record;
        use mcap::sans_io::LinearReadEvent;
        while !self.done {
            let event = match self.reader.next_event()? {
                Ok(e) => e,
                Err(e) => {
                    self.done = true;
                    return Some(Err(e));
                }
            };
            let (opcode, data) = match event {
                LinearReadEvent::ReadRequest(need) => {
                    let len = need.min(self.buf.len());
                    self.reader.insert(len).copy_from_slice(&self.buf[..len]);
                    self.reader.notify_read(len);
                    self.buf = &self.buf[len..];
                    continue;
                }
                LinearReadEvent::Record { opcode, data } => (opcode, data),
            };
            let record = match mcap::parse_record(opcode, data) {
                Ok(r) => r,
                Err(e) => {
                    self.done = true;
                    return Some(Err(e));
                }
            };
            match record {
                Record::Schema { header, .. } => {
                    self.schemas.insert(header.id, header.name);
                }
                Record::Channel(c) => {
                    let schema = match c.schema_id {
                        0 => None,
                        id => match self.schemas.get(&id) {
                            Some(name) => Some(name.clone()),
                            None => {
                                self.done = true;
                                return Some(Err(McapError::UnknownSchema(c.topic, id)));
                            }
                        },
                    };
                    let info = ChannelInfo {
                        topic: c.topic,
                        schema,
                        message_encoding: c.message_encoding,
                    };
                    self.channels.insert(c.id, std::sync::Arc::new(info));
                }
                Record::Message { header, data } => {
                    let Some(channel) = self.channels.get(&header.channel_id) else {
                        self.done = true;
                        return Some(Err(McapError::UnknownChannel(
                            header.sequence,
                            header.channel_id,
                        )));
                    };
                    return Some(Ok(RawMessage {
                        channel: channel.clone(),
                        log_time: header.log_time,
                        data: data.into_owned(),
                    }));
                }
                // The summary after it repeats schemas and channels; no messages follow.
                Record::DataEnd(_) => self.done = true,
                _ => {}
            }
        }
        None
    }
}

/// Errors of writing and reading recordings. Each names the file.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    /// The file could not be created, written, flushed or read.
    #[error("{path}: {source}")]
    Io {
        /// The recording.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// The MCAP layer failed (a write error, or a file that is not valid MCAP).
    #[error("{path}: {source}")]
    Mcap {
        /// The recording.
        path: PathBuf,
        /// The cause.
        #[source]
        source: McapError,
    },
    /// A channel's schema or encoding is not the one the reader expects.
    #[error("{path}: topic {topic} carries {found}, expected {expected}")]
    SchemaMismatch {
        /// The recording.
        path: PathBuf,
        /// The MCAP topic.
        topic: String,
        /// Schema name and message encoding found.
        found: String,
        /// What was expected.
        expected: String,
    },
    /// A recorder still writes the file: what it holds is a part of the run.
    #[error("{path}: is still being written (a recorder has it open): what it holds now is a part of the run; use it once the recorder has finished it (`deploy/pipeline down`, or its next segment)")]
    BeingWritten {
        /// The recording.
        path: PathBuf,
    },
    /// The recording has no robot description, or a damaged one.
    #[error("{path}: {message}")]
    Robot {
        /// The recording.
        path: PathBuf,
        /// What is missing or wrong.
        message: String,
    },
    /// A message's bytes are not a valid encoding of its type.
    #[error("{path}: message {index} on {topic}: {reason}")]
    BadMessage {
        /// The recording.
        path: PathBuf,
        /// The MCAP topic.
        topic: String,
        /// Index of the message on that topic.
        index: usize,
        /// What is wrong.
        reason: String,
    },
}

/// Name of the metadata record that holds the recording's robot description.
pub const ROBOT_METADATA: &str = "robot";

/// Encodes a message as CDR: the encapsulation header, then the struct's bytes.
pub fn encode<T: Message>(msg: &T) -> Vec<u8> {
    let mut buf = Vec::with_capacity(4 + std::mem::size_of::<T>());
    encode_into(msg, &mut buf);
    buf
}

/// Like [`encode`], into a reused buffer.
pub fn encode_into<T: Message>(msg: &T, buf: &mut Vec<u8>) {
    buf.clear();
    buf.extend_from_slice(&CDR_LE_HEADER);
    buf.extend_from_slice(bytemuck::bytes_of(msg));
}

/// Decodes a CDR message written by [`encode`] (or any little-endian CDR writer).
pub fn decode<T: Message>(data: &[u8]) -> Result<T, String> {
    let expected = 4 + std::mem::size_of::<T>();
    if data.len() != expected {
        return Err(format!(
            "{} bytes, expected {expected} for {}",
            data.len(),
            T::SCHEMA_NAME
        ));
    }
    if data[..4] != CDR_LE_HEADER {
        return Err(format!(
            "CDR header {:02x?}, expected {CDR_LE_HEADER:02x?} (little-endian CDR)",
            &data[..4]
        ));
    }
    Ok(bytemuck::pod_read_unaligned(&data[4..]))
}

/// Options of a new recording, with the documented defaults.
#[derive(Debug, Clone)]
pub struct RecordingOptions {
    chunk_size: u64,
    compression: bool,
}

impl Default for RecordingOptions {
    fn default() -> Self {
        RecordingOptions {
            chunk_size: DEFAULT_CHUNK_SIZE,
            compression: true,
        }
    }
}

impl RecordingOptions {
    /// zstd chunks of 1 MiB (uncompressed).
    pub fn new() -> Self {
        Self::default()
    }

    /// Uncompressed bytes per chunk; a crash loses at most the chunk being filled.
    pub fn chunk_size(mut self, bytes: u64) -> Self {
        self.chunk_size = bytes.max(1);
        self
    }

    /// zstd compression of chunks (on by default).
    pub fn compression(mut self, on: bool) -> Self {
        self.compression = on;
        self
    }

    /// Creates (truncates) the file and writes the MCAP header.
    pub fn create(self, path: impl AsRef<Path>) -> Result<RecordingWriter, RecordingError> {
        let path = path.as_ref().to_path_buf();
        let file = File::create(&path).map_err(|source| RecordingError::Io {
            path: path.clone(),
            source,
        })?;
        self.start(path, file)
    }

    /// Creates the file only if it does not exist (an [`RecordingError::Io`] of kind
    /// `AlreadyExists` otherwise), atomically: a recording is never overwritten. The one file
    /// it takes over is one a writer killed before its first bytes reached the disk left
    /// behind: nobody writes it, and it holds no more than a part of the MCAP magic, so no
    /// message (the header and magic are written at once, [`RecordingOptions::start`]).
    pub fn create_new(self, path: impl AsRef<Path>) -> Result<RecordingWriter, RecordingError> {
        let path = path.as_ref().to_path_buf();
        let io = |source| RecordingError::Io {
            path: path.clone(),
            source,
        };
        let exists = || std::io::Error::from(std::io::ErrorKind::AlreadyExists);
        let file = match std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&path)
        {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                let f = std::fs::OpenOptions::new()
                    .read(true)
                    .write(true)
                    .open(&path)
                    .map_err(io)?;
                // Locked: a live writer's (perhaps one that created it a moment ago).
                if f.try_lock().is_err() {
                    return Err(io(exists()));
                }
                let mut head = Vec::new();
                std::io::Read::read_to_end(
                    &mut std::io::Read::take(&f, mcap::MAGIC.len() as u64),
                    &mut head,
                )
                .map_err(io)?;
                let abandoned = head.len() < mcap::MAGIC.len() && mcap::MAGIC.starts_with(&head);
                if !abandoned {
                    return Err(io(exists()));
                }
                tracing::warn!(
                    "{}: taking over an empty segment a killed recorder left",
                    path.display()
                );
                let mut f = f;
                f.set_len(0).map_err(io)?;
                std::io::Seek::rewind(&mut f).map_err(io)?;
                f
            }
            Err(e) => return Err(io(e)),
        };
        // Lost to another writer between creating and locking: the file is theirs.
        self.start(path, file).map_err(|e| match e {
            RecordingError::Io { path, source }
                if source.kind() == std::io::ErrorKind::ResourceBusy =>
            {
                RecordingError::Io {
                    path,
                    source: exists(),
                }
            }
            e => e,
        })
    }

    fn start(self, path: PathBuf, file: File) -> Result<RecordingWriter, RecordingError> {
        // Held while the file is open, released when it closes (also by a crash): readers can
        // tell a file still being written from one a crash cut short ([`Recording::settled`]).
        // A file system without locks (some network mounts) just goes without. Taking a lock
        // this process already holds (a file taken over) succeeds.
        if let Err(std::fs::TryLockError::WouldBlock) = file.try_lock() {
            return Err(RecordingError::Io {
                path,
                source: std::io::Error::new(
                    std::io::ErrorKind::ResourceBusy,
                    "another process is writing this recording",
                ),
            });
        }
        let writer = WriteOptions::new()
            .profile(PROFILE)
            .library(concat!("echoloc-schemas ", env!("CARGO_PKG_VERSION")))
            .compression(self.compression.then_some(Compression::Zstd))
            .chunk_size(Some(self.chunk_size))
            // Chunks are built in memory and written whole when they end: a file cut short by a
            // crash ends at a record boundary (never in a chunk whose length is still the
            // placeholder the streaming mode writes first, which stops every reader there).
            .disable_seeking(true)
            .emit_message_indexes(true)
            .create(BufWriter::with_capacity(256 * 1024, file))
            .map_err(|source| RecordingError::Mcap {
                path: path.clone(),
                source,
            })?;
        let mut writer = writer;
        // The magic and header on disk now, not at the first flush: a writer killed before
        // then leaves a readable, empty recording rather than an empty file.
        writer.flush().map_err(|source| RecordingError::Mcap {
            path: path.clone(),
            source,
        })?;
        Ok(RecordingWriter {
            path,
            writer,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            buf: Vec::new(),
        })
    }
}

/// A channel of a [`RecordingWriter`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct ChannelId(u16);

/// An MCAP file being written.
pub struct RecordingWriter {
    path: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    schemas: HashMap<&'static str, u16>,
    channels: HashMap<String, u16>,
    buf: Vec<u8>,
}

impl RecordingWriter {
    fn mcap_err(&self, source: McapError) -> RecordingError {
        RecordingError::Mcap {
            path: self.path.clone(),
            source,
        }
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The channel for a topic, adding it (and its schema) on first use.
    pub fn channel<T: Message>(&mut self, topic: &Topic<T>) -> Result<ChannelId, RecordingError> {
        let name = topic.mcap_topic();
        if let Some(id) = self.channels.get(&name) {
            return Ok(ChannelId(*id));
        }
        let schema = match self.schemas.get(T::SCHEMA_NAME) {
            Some(id) => *id,
            None => {
                let id = self
                    .writer
                    .add_schema(T::SCHEMA_NAME, "ros2msg", T::DEFINITION.as_bytes())
                    .map_err(|e| self.mcap_err(e))?;
                self.schemas.insert(T::SCHEMA_NAME, id);
                id
            }
        };
        // rosbag2's reader requires this key under profile ros2.
        let metadata = BTreeMap::from([("offered_qos_profiles".to_string(), String::new())]);
        let id = self
            .writer
            .add_channel(schema, &name, "cdr", &metadata)
            .map_err(|e| self.mcap_err(e))?;
        self.channels.insert(name, id);
        Ok(ChannelId(id))
    }

    /// Writes a message; its log and publish time are its stamp, its MCAP sequence its `seq`
    /// (modulo 2^32).
    pub fn write<T: Message>(&mut self, channel: ChannelId, msg: &T) -> Result<(), RecordingError> {
        encode_into(msg, &mut self.buf);
        let header = MessageHeader {
            channel_id: channel.0,
            sequence: msg.seq() as u32,
            log_time: msg.stamp_ns(),
            publish_time: msg.stamp_ns(),
        };
        self.writer
            .write_to_known_channel(&header, &self.buf)
            .map_err(|e| RecordingError::Mcap {
                path: self.path.clone(),
                source: e,
            })
    }

    /// The channel for a message type that is not one of the bus's (e.g. Foxglove's
    /// `foxglove_msgs/msg/SceneUpdate`): `ros2msg` schema `definition`, `cdr` messages.
    pub fn raw_channel(
        &mut self,
        mcap_topic: &str,
        schema_name: &'static str,
        definition: &'static str,
    ) -> Result<ChannelId, RecordingError> {
        if let Some(id) = self.channels.get(mcap_topic) {
            return Ok(ChannelId(*id));
        }
        let schema = match self.schemas.get(schema_name) {
            Some(id) => *id,
            None => {
                let id = self
                    .writer
                    .add_schema(schema_name, "ros2msg", definition.as_bytes())
                    .map_err(|e| self.mcap_err(e))?;
                self.schemas.insert(schema_name, id);
                id
            }
        };
        let metadata = BTreeMap::from([("offered_qos_profiles".to_string(), String::new())]);
        let id = self
            .writer
            .add_channel(schema, mcap_topic, "cdr", &metadata)
            .map_err(|e| self.mcap_err(e))?;
        self.channels.insert(mcap_topic.to_string(), id);
        Ok(ChannelId(id))
    }

    /// Writes an already encoded CDR message (with its encapsulation header) to a
    /// [`RecordingWriter::raw_channel`], at `log_time_ns`.
    pub fn write_raw(
        &mut self,
        channel: ChannelId,
        sequence: u32,
        log_time_ns: u64,
        cdr: &[u8],
    ) -> Result<(), RecordingError> {
        let header = MessageHeader {
            channel_id: channel.0,
            sequence,
            log_time: log_time_ns,
            publish_time: log_time_ns,
        };
        self.writer
            .write_to_known_channel(&header, cdr)
            .map_err(|e| self.mcap_err(e))
    }

    /// Attaches a file (e.g. the world's metadata and MJCF): `name` as the recording will
    /// give it back, its media type, its bytes.
    pub fn attach(
        &mut self,
        name: &str,
        media_type: &str,
        data: &[u8],
        log_time_ns: u64,
    ) -> Result<(), RecordingError> {
        self.writer
            .attach(&mcap::Attachment {
                log_time: log_time_ns,
                create_time: log_time_ns,
                name: name.to_string(),
                media_type: media_type.to_string(),
                data: std::borrow::Cow::Borrowed(data),
            })
            .map_err(|e| self.mcap_err(e))
    }

    /// Writes a metadata record (name and string key-value pairs).
    pub fn write_metadata(
        &mut self,
        name: &str,
        values: BTreeMap<String, String>,
    ) -> Result<(), RecordingError> {
        self.writer
            .write_metadata(&Metadata {
                name: name.to_string(),
                metadata: values,
            })
            .map_err(|e| self.mcap_err(e))
    }

    /// Writes the robot the frames are from: the `robot` metadata record, its description's
    /// JSON under key `json` (see [`crate::robot`]).
    pub fn write_robot(&mut self, robot: &crate::Robot) -> Result<(), RecordingError> {
        self.write_metadata(
            ROBOT_METADATA,
            BTreeMap::from([("json".to_string(), robot.to_json())]),
        )
    }

    /// Ends the current chunk and pushes everything to the OS, so that a crash after this loses
    /// nothing written before it.
    pub fn flush(&mut self) -> Result<(), RecordingError> {
        self.writer.flush().map_err(|e| self.mcap_err(e))
    }

    /// Writes the summary and indexes and closes the file.
    pub fn finish(mut self) -> Result<RecordingSummary, RecordingError> {
        let summary = self.writer.finish().map_err(|e| self.mcap_err(e))?;
        let stats = summary.stats.clone().unwrap_or_default();
        let mut messages_per_topic = BTreeMap::new();
        for (id, ch) in &summary.channels {
            let n = stats.channel_message_counts.get(id).copied().unwrap_or(0);
            messages_per_topic.insert(ch.topic.clone(), n);
        }
        let mut inner = self.writer.into_inner();
        std::io::Write::flush(&mut inner).map_err(|source| RecordingError::Io {
            path: self.path.clone(),
            source,
        })?;
        inner
            .get_ref()
            .sync_all()
            .map_err(|source| RecordingError::Io {
                path: self.path.clone(),
                source,
            })?;
        Ok(RecordingSummary {
            messages: stats.message_count,
            chunks: summary.chunk_indexes.len(),
            messages_per_topic,
        })
    }
}

/// A file attached to a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AttachedFile {
    /// Its name in the recording (e.g. `world/p2.toml`).
    pub name: String,
    /// Its media type.
    pub media_type: String,
    /// Its bytes.
    pub data: Vec<u8>,
}

/// A metadata record: its name and string key-value pairs.
pub type MetadataRecord = (String, BTreeMap<String, String>);

/// What a finished recording holds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RecordingSummary {
    /// Messages in the file.
    pub messages: u64,
    /// Chunks in the file.
    pub chunks: usize,
    /// Messages per MCAP topic.
    pub messages_per_topic: BTreeMap<String, u64>,
}

/// A recording opened for reading. Files cut short (no summary, a torn last chunk) are read
/// up to their last complete record, and say so in [`Recording::is_complete`].
pub struct Recording {
    path: PathBuf,
    data: Vec<u8>,
    summary: Option<Summary>,
    being_written: bool,
}

impl Recording {
    /// Reads the file and its summary, if it has one.
    pub fn open(path: impl AsRef<Path>) -> Result<Recording, RecordingError> {
        let path = path.as_ref().to_path_buf();
        let io = |source| RecordingError::Io {
            path: path.clone(),
            source,
        };
        let mut file = File::open(&path).map_err(io)?;
        // Its writer holds an exclusive lock while it writes.
        let being_written = matches!(
            file.try_lock_shared(),
            Err(std::fs::TryLockError::WouldBlock)
        );
        let mut data = Vec::new();
        std::io::Read::read_to_end(&mut file, &mut data).map_err(io)?;
        drop(file);
        if data.len() < mcap::MAGIC.len() || data[..mcap::MAGIC.len()] != *mcap::MAGIC {
            return Err(RecordingError::Mcap {
                path,
                source: McapError::BadMagic,
            });
        }
        // A file without a valid footer and summary (a crash) is still readable linearly.
        let summary = Summary::read(&data).ok().flatten();
        Ok(Recording {
            path,
            data,
            summary,
            being_written,
        })
    }

    /// The recording, or [`RecordingError::BeingWritten`] if a recorder was still writing it
    /// when it was read (what was read is a part of the run; a file a crash cut short is not
    /// being written): for the readers that take a recording as the whole run (training,
    /// evaluation, replay).
    pub fn settled(self) -> Result<Recording, RecordingError> {
        if self.being_written {
            return Err(RecordingError::BeingWritten { path: self.path });
        }
        Ok(self)
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Whether the file was finished (has its summary and footer).
    pub fn is_complete(&self) -> bool {
        self.summary.is_some()
    }

    /// MCAP topics and their message counts (from the summary, or by a scan of a cut-short file).
    pub fn topics(&self) -> Result<BTreeMap<String, u64>, RecordingError> {
        if let Some(s) = &self.summary {
            let stats = s.stats.clone().unwrap_or_default();
            return Ok(s
                .channels
                .iter()
                .map(|(id, ch)| {
                    let n = stats.channel_message_counts.get(id).copied().unwrap_or(0);
                    (ch.topic.clone(), n)
                })
                .collect());
        }
        let mut counts = BTreeMap::new();
        for m in self.stream()? {
            match m {
                Ok(m) => *counts.entry(m.channel.topic.clone()).or_insert(0) += 1,
                Err(McapError::UnexpectedEof) => break, // torn tail of a cut-short file
                Err(source) => {
                    return Err(RecordingError::Mcap {
                        path: self.path.clone(),
                        source,
                    })
                }
            }
        }
        Ok(counts)
    }

    /// The log times of every message on MCAP topic `mcap_topic` (of any schema: the world's
    /// drawings too), in file order, ns.
    pub fn log_times(&self, mcap_topic: &str) -> Result<Vec<u64>, RecordingError> {
        let mut out = Vec::new();
        for m in self.stream()? {
            match m {
                Ok(m) if m.channel.topic == mcap_topic => out.push(m.log_time),
                Ok(_) => {}
                Err(McapError::UnexpectedEof) if !self.is_complete() => break,
                Err(source) => {
                    return Err(RecordingError::Mcap {
                        path: self.path.clone(),
                        source,
                    })
                }
            }
        }
        Ok(out)
    }

    /// Every message of the file, in order: mcap's sans-io reader with each chunk's CRC
    /// checked (a flipped bit in a chunk would otherwise read as a message with another value:
    /// zstd passes many such bits through) and a limit on the size of a record (mcap's
    /// `MessageStream` has none, and reserves whatever a damaged length field claims).
    fn stream(&self) -> Result<Messages<'_>, RecordingError> {
        // Prevalidated: a chunk's CRC is checked before any of its records is read, so none of
        // a damaged chunk's messages gets out, nor a record that only looks like data end.
        let options = mcap::sans_io::LinearReaderOptions::default()
            .with_skip_end_magic(!self.is_complete())
            .with_prevalidate_chunk_crcs(true)
            .with_record_length_limit(MAX_CHUNK_BYTES as usize);
        Ok(Messages {
            buf: &self.data,
            reader: mcap::sans_io::LinearReader::new_with_options(options),
            schemas: HashMap::new(),
            channels: HashMap::new(),
            done: false,
        })
    }

    /// Every message of `topic`, in file order. Fails if the topic carries another type.
    pub fn read<T: Message>(&self, topic: &Topic<T>) -> Result<Vec<T>, RecordingError> {
        let name = topic.mcap_topic();
        let mut out = Vec::new();
        for m in self.stream()? {
            let m = match m {
                Ok(m) => m,
                // The torn tail of a cut-short file; any other error (a failed chunk CRC, an
                // unknown channel) is damage, in a cut-short file too.
                Err(McapError::UnexpectedEof) if !self.is_complete() => break,
                Err(source) => {
                    return Err(RecordingError::Mcap {
                        path: self.path.clone(),
                        source,
                    })
                }
            };
            if m.channel.topic != name {
                continue;
            }
            let schema = m.channel.schema.as_deref();
            if schema != Some(T::SCHEMA_NAME) || m.channel.message_encoding != "cdr" {
                return Err(RecordingError::SchemaMismatch {
                    path: self.path.clone(),
                    topic: name,
                    found: format!(
                        "{} as {}",
                        schema.unwrap_or("no schema"),
                        m.channel.message_encoding
                    ),
                    expected: format!("{} as cdr", T::SCHEMA_NAME),
                });
            }
            let msg = decode::<T>(&m.data).map_err(|reason| RecordingError::BadMessage {
                path: self.path.clone(),
                topic: name.clone(),
                index: out.len(),
                reason,
            })?;
            out.push(msg);
        }
        Ok(out)
    }

    /// The metadata records: name and key-value pairs.
    pub fn metadata(&self) -> Result<Vec<MetadataRecord>, RecordingError> {
        let mcap_err = |source| RecordingError::Mcap {
            path: self.path.clone(),
            source,
        };
        if let Some(s) = &self.summary {
            return s
                .metadata_indexes
                .iter()
                .map(|i| {
                    mcap::read::metadata(&self.data, i)
                        .map(|m| (m.name, m.metadata))
                        .map_err(mcap_err)
                })
                .collect();
        }
        self.linear(|record| match record {
            mcap::records::Record::Metadata(m) => Some((m.name, m.metadata)),
            _ => None,
        })
    }

    /// The attached files (name, media type, bytes), in file order.
    pub fn attachments(&self) -> Result<Vec<AttachedFile>, RecordingError> {
        let mcap_err = |source| RecordingError::Mcap {
            path: self.path.clone(),
            source,
        };
        if let Some(s) = &self.summary {
            return s
                .attachment_indexes
                .iter()
                .map(|i| {
                    mcap::read::attachment(&self.data, i)
                        .map(|a| AttachedFile {
                            name: a.name,
                            media_type: a.media_type,
                            data: a.data.into_owned(),
                        })
                        .map_err(mcap_err)
                })
                .collect();
        }
        self.linear(|record| match record {
            mcap::records::Record::Attachment { header, data, .. } => Some(AttachedFile {
                name: header.name,
                media_type: header.media_type,
                data: data.into_owned(),
            }),
            _ => None,
        })
    }

    /// The records `pick` takes, read linearly (a file without a summary: a crash-cut one),
    /// up to the first record that does not parse.
    fn linear<T>(
        &self,
        mut pick: impl FnMut(mcap::records::Record<'_>) -> Option<T>,
    ) -> Result<Vec<T>, RecordingError> {
        let reader = mcap::read::LinearReader::new_with_options(
            &self.data,
            ReadOptions::IgnoreEndMagic | ReadOptions::ValidateChunkCrcs,
        )
        .map_err(|source| RecordingError::Mcap {
            path: self.path.clone(),
            source,
        })?;
        Ok(reader.map_while(Result::ok).filter_map(&mut pick).collect())
    }

    /// The robot its frames are from (the `robot` metadata record). A recording without one was
    /// made before echoloc described its robots (its topics are `/epuck/...`): re-record it.
    pub fn robot(&self) -> Result<crate::Robot, RecordingError> {
        let bad = |message: String| RecordingError::Robot {
            path: self.path.clone(),
            message,
        };
        let origin = format!("{} (robot metadata)", self.path.display());
        let mut robots = Vec::new();
        for (name, record) in self.metadata()? {
            if name != ROBOT_METADATA {
                continue;
            }
            let json = record.get("json").ok_or_else(|| {
                bad(format!(
                    "a '{ROBOT_METADATA}' metadata record has no 'json' key"
                ))
            })?;
            robots.push(crate::Robot::from_json(json, &origin).map_err(|e| bad(e.to_string()))?);
        }
        let first = robots.first().ok_or_else(|| {
            bad(format!(
                "no '{ROBOT_METADATA}' metadata record: the recording does not say which robot \
                 its frames are from (made before echoloc described its robots, with topics \
                 /epuck/..., or by a recorder that could not find its source's description: \
                 its log says why); record it again"
            ))
        })?;
        // One run, one robot: frames of two would be read as one's.
        if let Some(d) = robots.iter().find_map(|r| r.difference(first)) {
            return Err(bad(format!(
                "it holds two robot descriptions ({d}): frames of two robots in one recording"
            )));
        }
        Ok(first.clone())
    }

    /// The frames of sensor topic `topic` and the robot they are from ([`Recording::robot`]);
    /// a frame whose counts are not that robot's is an error naming it.
    pub fn read_robot_frames(
        &self,
        topic: &Topic<crate::SensorFrame>,
    ) -> Result<(crate::Robot, Vec<crate::SensorFrame>), RecordingError> {
        let robot = self.robot()?;
        let frames = self.read(topic)?;
        check_layout(&robot, &frames, &self.path, topic, "")?;
        Ok((robot, frames))
    }

    /// The run's description (the first `run` metadata record: world, seed, source, …);
    /// empty if the recording has none.
    pub fn run_info(&self) -> Result<BTreeMap<String, String>, RecordingError> {
        Ok(self
            .metadata()?
            .into_iter()
            .find(|(name, _)| name == "run")
            .map(|(_, m)| m)
            .unwrap_or_default())
    }
}

/// The path of segment `n` of a recording whose first segment is `first`: `first` itself for
/// 0, then `<stem>.<n>.<ext>` (`live-17.mcap`, `live-17.1.mcap`, …). A recorder that restarts
/// writes the next segment; it never writes into an existing file.
pub fn segment_path(first: &Path, n: u32) -> PathBuf {
    if n == 0 {
        return first.to_path_buf();
    }
    let stem = first
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = match first.extension() {
        Some(ext) => format!("{stem}.{n}.{}", ext.to_string_lossy()),
        None => format!("{stem}.{n}"),
    };
    first.with_file_name(name)
}

/// The segments of the recording whose first segment is `first` that exist, in order.
pub fn segments(first: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if first.exists() {
        out.push(first.to_path_buf());
    }
    // Segments are numbered consecutively; tolerate a few missing (deleted by hand).
    let (mut n, mut misses) = (1u32, 0u32);
    while misses < 16 {
        let p = segment_path(first, n);
        if p.exists() {
            out.push(p);
            misses = 0;
        } else {
            misses += 1;
        }
        n += 1;
    }
    out
}

/// One topic of a recording in segments, as one stream.
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentedTopic<T> {
    /// The messages in `seq` order, each once.
    pub messages: Vec<T>,
    /// Messages found twice (identical; a recorder killed between flushing a chunk and
    /// recording that it had).
    pub duplicates: u64,
}

/// Reads `topic` from the segments of one recording, in order, as one stream: a message that
/// repeats one already read is dropped if identical and an error if not. Segments cut short by
/// a crash are read up to their last complete chunk.
pub fn read_segments<T: Message>(
    segments: &[PathBuf],
    topic: &Topic<T>,
) -> Result<SegmentedTopic<T>, RecordingError> {
    let mut out: SegmentedTopic<T> = SegmentedTopic {
        messages: Vec::new(),
        duplicates: 0,
    };
    for path in segments {
        let rec = Recording::open(path)?;
        for (index, m) in rec.read(topic)?.into_iter().enumerate() {
            match out.messages.last() {
                Some(last) if m.seq() <= last.seq() => {
                    let at = out.messages.partition_point(|x| x.seq() < m.seq());
                    let same = out
                        .messages
                        .get(at)
                        .is_some_and(|x| bytemuck::bytes_of(x) == bytemuck::bytes_of(&m));
                    if !same {
                        return Err(RecordingError::BadMessage {
                            path: path.clone(),
                            topic: topic.mcap_topic(),
                            index,
                            reason: format!(
                                "seq {} goes back (after {}) and is not a repeat of the message recorded with that seq",
                                m.seq(),
                                last.seq()
                            ),
                        });
                    }
                    out.duplicates += 1;
                }
                _ => out.messages.push(m),
            }
        }
    }
    Ok(out)
}

/// A sensor topic over a recording's segments with the robot its frames are from: every segment
/// must name the same robot, and every frame must have that robot's layout (a frame whose counts
/// are another robot's is an error naming the segment, the message and both layouts).
pub fn read_robot_frames(
    segments: &[PathBuf],
    topic: &Topic<crate::SensorFrame>,
) -> Result<(crate::Robot, SegmentedTopic<crate::SensorFrame>), RecordingError> {
    let first = segments.first().ok_or_else(|| RecordingError::Robot {
        path: PathBuf::new(),
        message: "no recording given".into(),
    })?;
    let robot = Recording::open(first)?.robot()?;
    for path in &segments[1..] {
        let other = Recording::open(path)?.robot()?;
        if let Some(d) = other.difference(&robot) {
            return Err(RecordingError::Robot {
                path: path.clone(),
                message: format!(
                    "its robot is not the one of {} ({d}): segments of one run have one robot",
                    first.display()
                ),
            });
        }
    }
    let frames = read_segments(segments, topic)?;
    check_layout(
        &robot,
        &frames.messages,
        first,
        topic,
        " of the run, counted over its segments",
    )?;
    Ok((robot, frames))
}

/// Refuses the first of `frames` whose counts are not `robot`'s (`index` says which frame,
/// `counted` how it is counted).
fn check_layout(
    robot: &crate::Robot,
    frames: &[crate::SensorFrame],
    path: &Path,
    topic: &Topic<crate::SensorFrame>,
    counted: &str,
) -> Result<(), RecordingError> {
    for (index, f) in frames.iter().enumerate() {
        if let Err(reason) = robot.check_frame(f) {
            return Err(RecordingError::BadMessage {
                path: path.to_path_buf(),
                topic: topic.mcap_topic(),
                index,
                reason: format!("{reason} (frame {index}{counted})"),
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_new_recording_has_its_magic_on_disk_at_once_and_only_an_abandoned_empty_file_is_taken_over(
    ) {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r.mcap");
        let w = RecordingOptions::default().create_new(&p).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert!(bytes.starts_with(mcap::MAGIC), "{} bytes", bytes.len());
        // A live writer's file, and a file with a header: never taken.
        for _ in 0..2 {
            let e = RecordingOptions::default().create_new(&p).err().unwrap();
            assert!(
                matches!(&e, RecordingError::Io { source, .. } if source.kind() == std::io::ErrorKind::AlreadyExists),
                "{e}"
            );
        }
        drop(w);
        assert!(RecordingOptions::default().create_new(&p).is_err());
        // What a writer killed between creating and its first write leaves: taken over.
        for left in [&b""[..], &mcap::MAGIC[..3]] {
            let q = dir.path().join("empty.mcap");
            std::fs::write(&q, left).unwrap();
            let mut w = RecordingOptions::default().create_new(&q).unwrap();
            let ch = w.channel(&crate::topic::sensors()).unwrap();
            w.write(ch, &crate::SensorFrame::default()).unwrap();
            w.finish().unwrap();
            let r = Recording::open(&q).unwrap();
            assert_eq!(r.read(&crate::topic::sensors()).unwrap().len(), 1);
            std::fs::remove_file(&q).unwrap();
        }
        // A file of other bytes is somebody's: left alone.
        let q = dir.path().join("other.mcap");
        std::fs::write(&q, b"abc").unwrap();
        assert!(RecordingOptions::default().create_new(&q).is_err());
        assert_eq!(std::fs::read(&q).unwrap(), b"abc");
    }
    use crate::msg::{Prediction, SensorFrame, Task, Truth};
    use crate::topic;

    fn frame(i: u64) -> SensorFrame {
        SensorFrame::new(
            i,
            (i + 1) * 32_000_000,
            &[i as f32 * 1e-3; 8],
            &[0.5, -0.25 * i as f32],
        )
    }

    #[test]
    fn a_recording_names_one_robot_and_two_different_ones_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let write = |name: &str, robots: &[crate::Robot]| {
            let path = dir.path().join(name);
            let mut w = RecordingOptions::new().create(&path).unwrap();
            let ch = w.channel(&topic::sensors()).unwrap();
            for r in robots {
                w.write_robot(r).unwrap();
            }
            w.write(ch, &frame(0)).unwrap();
            w.finish().unwrap();
            path
        };
        let near = crate::Robot::epuck(0.05).unwrap();
        let far = crate::Robot::epuck(0.15).unwrap();
        let one = write("one.mcap", &[far.clone(), far.clone()]);
        assert_eq!(Recording::open(&one).unwrap().robot().unwrap(), far);
        let two = write("two.mcap", &[far.clone(), near]);
        let e = Recording::open(&two)
            .unwrap()
            .robot()
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("two.mcap") && e.contains("two robot descriptions") && e.contains("0.05"),
            "{e}"
        );
        let none = write("none.mcap", &[]);
        let e = Recording::open(&none)
            .unwrap()
            .robot()
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("none.mcap") && e.contains("record it again"),
            "{e}"
        );
        // Frames read with their robot: the layout of every frame is checked.
        let (robot, frames) =
            read_robot_frames(std::slice::from_ref(&one), &topic::sensors()).unwrap();
        assert_eq!((robot, frames.messages.len()), (far, 1));
    }

    #[test]
    fn round_trip_keeps_every_message_and_metadata() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rt.mcap");
        let mut w = RecordingOptions::new()
            .chunk_size(4096)
            .create(&path)
            .unwrap();
        let s = w.channel(&topic::sensors()).unwrap();
        let t = w.channel(&topic::truth()).unwrap();
        let p = w.channel(&topic::prediction(Task::Rooms)).unwrap();
        assert_eq!(
            w.channel(&topic::sensors()).unwrap(),
            s,
            "channels are cached"
        );
        let frames: Vec<_> = (0..1000).map(frame).collect();
        let truths: Vec<_> = (0..1000)
            .map(|i| Truth {
                seq: i,
                x: i as f64,
                location: (i % 30) as i32,
                ..Default::default()
            })
            .collect();
        for (f, tr) in frames.iter().zip(&truths) {
            w.write(s, f).unwrap();
            w.write(t, tr).unwrap();
        }
        let pred = Prediction {
            task: Task::Rooms as u32,
            num_classes: 4,
            winner: 2,
            ..Default::default()
        };
        w.write(p, &pred).unwrap();
        w.write_metadata(
            "run",
            BTreeMap::from([("world".to_string(), "p2".to_string())]),
        )
        .unwrap();
        let summary = w.finish().unwrap();
        assert_eq!(summary.messages, 2001);
        assert!(summary.chunks > 1);

        let r = Recording::open(&path).unwrap();
        assert!(r.is_complete());
        assert_eq!(r.read(&topic::sensors()).unwrap(), frames);
        assert_eq!(r.read(&topic::truth()).unwrap(), truths);
        assert_eq!(r.read(&topic::prediction(Task::Rooms)).unwrap(), vec![pred]);
        assert!(r.read(&topic::downsampled(10)).unwrap().is_empty());
        assert_eq!(r.topics().unwrap()["/echoloc/sensors"], 1000);
        let md = r.metadata().unwrap();
        assert_eq!(
            md,
            vec![(
                "run".to_string(),
                BTreeMap::from([("world".to_string(), "p2".to_string())])
            )]
        );
    }

    #[test]
    fn reading_a_topic_as_the_wrong_type_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.mcap");
        let mut w = RecordingOptions::new().create(&path).unwrap();
        let s = w.channel(&topic::sensors()).unwrap();
        w.write(s, &frame(0)).unwrap();
        w.finish().unwrap();
        let r = Recording::open(&path).unwrap();
        // A Truth reader pointed at the sensors topic: same name, other schema.
        let wrong: Topic<Truth> = Topic::<Truth>::new("echoloc/sensors".into());
        let e = r.read(&wrong).unwrap_err();
        assert!(matches!(e, RecordingError::SchemaMismatch { .. }), "{e}");
        assert!(e.to_string().contains("t.mcap"), "{e}");
    }

    #[test]
    fn a_file_cut_short_is_read_up_to_its_last_complete_chunk() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cut.mcap");
        let mut w = RecordingOptions::new()
            .chunk_size(2048)
            .create(&path)
            .unwrap();
        let s = w.channel(&topic::sensors()).unwrap();
        for i in 0..500 {
            w.write(s, &frame(i)).unwrap();
        }
        w.flush().unwrap();
        let flushed = std::fs::metadata(&path).unwrap().len();
        w.finish().unwrap();
        // Cut inside the summary section, and again in the middle of the data.
        let full = std::fs::read(&path).unwrap();
        for cut in [flushed as usize + 3, flushed as usize / 2] {
            std::fs::write(&path, &full[..cut]).unwrap();
            let r = Recording::open(&path).unwrap();
            assert!(!r.is_complete());
            let got = r.read(&topic::sensors()).unwrap();
            assert!(!got.is_empty());
            assert_eq!(
                got[..],
                (0..got.len() as u64).map(frame).collect::<Vec<_>>()[..]
            );
            if cut > flushed as usize {
                assert_eq!(got.len(), 500);
            }
        }
    }

    #[test]
    fn not_an_mcap_file_is_an_error_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("junk.mcap");
        std::fs::write(&path, b"definitely not mcap").unwrap();
        let e = Recording::open(&path).err().unwrap();
        assert!(e.to_string().contains("junk.mcap"), "{e}");
        let e = Recording::open(dir.path().join("missing.mcap"))
            .err()
            .unwrap();
        assert!(e.to_string().contains("missing.mcap"), "{e}");
    }

    #[test]
    fn decode_rejects_wrong_sizes_and_headers() {
        let mut bytes = encode(&frame(3));
        assert_eq!(decode::<SensorFrame>(&bytes).unwrap(), frame(3));
        assert!(decode::<SensorFrame>(&bytes[..20]).is_err());
        bytes[1] = 0; // big-endian CDR
        assert!(decode::<SensorFrame>(&bytes)
            .unwrap_err()
            .contains("header"));
    }
}

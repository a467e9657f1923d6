//! MCAP logging off the control thread (docs/design.md section 6).
//!
//! [`McapLogger::log`] serialises a JSON message into a recycled buffer, queues it and returns;
//! a background writer thread compresses (zstd or lz4 chunks) and writes it. Each topic is one
//! MCAP channel with `json` message encoding and a `jsonschema` schema inferred from the topic's
//! first message, so the file opens in Foxglove and with the official `mcap` readers.
//!
//! Durability: at least every `flush_every` (and on [`McapLogger::flush`]) the writer closes the
//! current chunk and hands the bytes to the OS. Chunks are built in memory and reach the file
//! whole, each write followed by a provisional end of file (a `DataEnd` record, a `Footer`
//! without a summary section and the closing magic) that the next write overwrites. So the file
//! on disk is a complete MCAP file at every moment: a process killed with SIGKILL leaves one that
//! every reader opens, with every message logged up to the last flush, only without the index of
//! the summary section. [`McapLogger::close`] writes the real summary and footer and `fsync`s.
//!
//! The caller never waits for the writer. `log` takes no lock the writer thread ever takes and
//! frees no memory the writer allocated, nor the writer any the caller did: on a loaded machine
//! a writer preempted while holding a lock (its own, or the allocator's arena lock when it frees
//! a buffer another thread allocated) would otherwise hold the control tick for a scheduler time
//! slice, 12-20 ms measured. So:
//! - the queue is a bounded lock-free channel (`std::sync::mpsc::sync_channel`'s array; the
//!   writer never blocks on it, so a send never takes the channel's waker lock);
//! - a message travels as bytes in a buffer the writer hands back through a second lock-free
//!   queue (a pool), so it is allocated and freed on the logging side only;
//! - the writer polls the queue every 2 ms while messages come and parks after 200 ms without
//!   any; only then does `log` wake it (one `unpark`, no lock);
//! - a failed write is an atomic flag on the caller's side (its message is read only once set).
//!
//! When the writer falls behind by [`LoggerOptions::queue_messages`] messages or
//! [`LoggerOptions::queue_bytes`] bytes (a stalled disk), memory stays bounded and
//! [`LoggerOptions::when_full`] decides: [`WhenFull::Drop`] (the default) drops the message and
//! counts it ([`LoggerStats::dropped`]; its channel's sequence number is skipped, so the gap
//! shows in the file), because a control loop must never wait on the disk; [`WhenFull::Block`]
//! waits for room, for bulk copies such as `recover-log` that must keep every message.

use crate::error::{CoreError, Result};
use serde_json::{json, Map, Value};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{fence, AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{self, Receiver, Sender, SyncSender, TryRecvError, TrySendError};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::{JoinHandle, Thread};
use std::time::{Duration, Instant};

/// Chunk compression of the MCAP file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum LogCompression {
    /// zstd (default): best ratio, the format's common choice.
    #[default]
    Zstd,
    /// lz4: faster, larger.
    Lz4,
    /// Uncompressed chunks.
    None,
}

impl LogCompression {
    /// Parses `"zstd"`, `"lz4"` or `None` / `"none"`.
    pub fn from_name(name: Option<&str>) -> Result<Self> {
        match name {
            Some("zstd") => Ok(LogCompression::Zstd),
            Some("lz4") => Ok(LogCompression::Lz4),
            None | Some("none") => Ok(LogCompression::None),
            Some(other) => Err(CoreError::value(
                "compression",
                format!("unknown compression {other:?}; expected \"zstd\", \"lz4\" or None"),
            )),
        }
    }

    fn to_mcap(self) -> Option<mcap::Compression> {
        match self {
            LogCompression::Zstd => Some(mcap::Compression::Zstd),
            LogCompression::Lz4 => Some(mcap::Compression::Lz4),
            LogCompression::None => None,
        }
    }
}

/// What [`McapLogger::log`] does with a message when the writer has fallen a whole queue behind
/// (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum WhenFull {
    /// Drop the message and count it (default): the caller never waits, whatever the disk does.
    #[default]
    Drop,
    /// Wait until the writer has room: every message is kept (bulk copies, never a control tick).
    Block,
}

impl WhenFull {
    /// Parses `"drop"` or `"block"`.
    pub fn from_name(name: &str) -> Result<Self> {
        match name {
            "drop" => Ok(WhenFull::Drop),
            "block" => Ok(WhenFull::Block),
            other => Err(CoreError::value(
                "when_full",
                format!("unknown policy {other:?}; expected \"drop\" or \"block\""),
            )),
        }
    }
}

/// Options of a [`McapLogger`].
#[derive(Clone, Debug)]
pub struct LoggerOptions {
    /// Chunk compression.
    pub compression: LogCompression,
    /// Longest time a logged message waits before it is flushed to the OS.
    pub flush_every: Duration,
    /// Uncompressed chunk size (bytes) at which a chunk is closed even between flushes.
    pub chunk_size: u64,
    /// Most messages queued for the writer (at least 1).
    pub queue_messages: usize,
    /// Most bytes of serialised messages queued for the writer (at least 1; a single larger
    /// message is still queued when the queue is empty).
    pub queue_bytes: usize,
    /// What a message does when the queue is full.
    pub when_full: WhenFull,
    /// Write a message index per channel after each chunk. Off by default: the `mcap` writer
    /// keeps each chunk's index (a `ChunkIndex` in memory until `close`, for the summary) and
    /// with message indexes on, each such entry also holds a map of the chunk's message-index
    /// offsets, ~150 bytes more per chunk; with a chunk closed at every flush (10 per second at
    /// a 100 ms flush) that was most of a long run's memory growth. Readers do not need
    /// them (they scan a chunk's records; a chunk of one flush is small).
    pub message_indexes: bool,
    /// Niceness added to the writer thread (Linux; 0: as the caller's, up to 19: lowest): a
    /// compressing writer then yields the cores to the control and inference threads.
    pub writer_nice: i32,
    /// Replace an existing file at the path. Off by default: an existing file is refused, and
    /// even with it on, only an empty file or an MCAP log ElasticFlow wrote is replaced (its
    /// header's library is `elasticflow/...`); anything else there is never truncated.
    pub overwrite: bool,
}

impl Default for LoggerOptions {
    fn default() -> Self {
        LoggerOptions {
            compression: LogCompression::Zstd,
            // 0.5 s: each flush closes a chunk, and the summary's index of every chunk stays in
            // memory until close (~200 bytes per chunk): 2 chunks/s is ~0.03 MB/min over a run,
            // against ~0.13 MB/min at 0.1 s (benches/soak.py)
            flush_every: Duration::from_millis(500),
            chunk_size: 1 << 20,
            // 8192 messages: 34 s of an 80 Hz loop logging 3 topics
            queue_messages: 8192,
            queue_bytes: 64 << 20,
            when_full: WhenFull::Drop,
            message_indexes: false,
            writer_nice: 0,
            overwrite: false,
        }
    }
}

/// Counters of a [`McapLogger`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LoggerStats {
    /// Messages accepted by `log` (queued for the writer).
    pub logged: u64,
    /// Messages written by the writer thread.
    pub written: u64,
    /// Flushes to the OS so far.
    pub flushes: u64,
    /// Messages `log` dropped because the queue was full ([`WhenFull::Drop`]).
    pub dropped: u64,
}

enum Command {
    /// Shared with the topic's entry on the logging side, which frees them (not the writer).
    Channel {
        topic: Arc<str>,
        schema: Arc<[u8]>,
    },
    Message {
        channel: usize,
        sequence: u32,
        t_ns: u64,
        /// The payload as JSON, in a buffer of the pool (handed back once written).
        data: Vec<u8>,
    },
    Metadata {
        name: String,
        entries: BTreeMap<String, String>,
    },
    Flush(Sender<std::result::Result<(), String>>),
}

/// Empty buffers the writer can hand back beyond one per queue slot (each logging thread holds
/// at most one between taking it and queueing it): more than that in use at once, and the
/// writer frees the rest itself, as a plain queue would.
const POOL_SLACK: usize = 64;
/// Largest capacity (bytes) of a buffer kept for reuse; a larger one is freed by the caller.
const POOL_BUFFER_BYTES: usize = 64 << 10;
/// Capacity (bytes) of a new buffer.
const NEW_BUFFER_BYTES: usize = 256;

#[derive(Default)]
struct Shared {
    /// The first failed write, one line; read only once `failed` is set.
    error: Mutex<Option<String>>,
    failed: AtomicBool,
    logged: AtomicU64,
    written: AtomicU64,
    flushes: AtomicU64,
    dropped: AtomicU64,
    /// Bytes of messages queued and not yet written.
    queued_bytes: AtomicUsize,
    /// The writer is parked until woken (no message for a while): `log` unparks it.
    parked: AtomicBool,
    /// Tests stall the writer by holding this: it takes it before writing each message.
    #[cfg(test)]
    stall: Mutex<()>,
}

impl Shared {
    fn error(&self) -> Option<String> {
        if !self.failed.load(Ordering::Acquire) {
            return None; // the logging side never touches the lock while all is well
        }
        self.error.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }
    fn set_error(&self, msg: String) {
        let mut e = self.error.lock().unwrap_or_else(|e| e.into_inner());
        if e.is_none() {
            *e = Some(msg);
        }
        self.failed.store(true, Ordering::Release);
    }
    fn is_failed(&self) -> bool {
        self.failed.load(Ordering::Acquire)
    }
}

/// A topic's channel and the sequence number of its next message.
struct Topic {
    channel: usize,
    next: u32,
    /// The name and schema the writer was given, kept so that the writer never frees them.
    _announced: (Arc<str>, Arc<[u8]>),
}

/// The logging side's state, behind a lock that the writer thread never takes.
struct Inner {
    tx: Option<SyncSender<Command>>,
    topics: HashMap<String, Topic>,
    /// Empty buffers handed back by the writer.
    pool: Receiver<Vec<u8>>,
    worker: Option<JoinHandle<()>>,
}

/// What became of a command given to the writer.
enum Queued {
    Yes,
    /// The queue was full ([`WhenFull::Drop`]): the command was dropped (freed on this side).
    Full,
}

/// An MCAP file being written by a background thread. `Send + Sync`: any thread may log.
pub struct McapLogger {
    path: PathBuf,
    inner: Mutex<Inner>,
    shared: Arc<Shared>,
    writer: Thread,
    queue_bytes: usize,
    when_full: WhenFull,
}

/// The JSON schema of a value, as inferred from one message: numbers are `number`, arrays take
/// the schema of their first element, objects list their properties (none required).
pub fn infer_schema(value: &Value) -> Value {
    match value {
        Value::Null => json!({}),
        Value::Bool(_) => json!({"type": "boolean"}),
        Value::Number(_) => json!({"type": "number"}),
        Value::String(_) => json!({"type": "string"}),
        Value::Array(items) => match items.first() {
            Some(first) => json!({"type": "array", "items": infer_schema(first)}),
            None => json!({"type": "array"}),
        },
        Value::Object(map) => {
            let props: Map<String, Value> = map
                .iter()
                .map(|(k, v)| (k.clone(), infer_schema(v)))
                .collect();
            json!({"type": "object", "properties": props})
        }
    }
}

/// Whether the file at `path` is an MCAP log this library wrote: the MCAP magic, then a header
/// record whose `library` string starts with `elasticflow/` (reads at most 4 KiB).
pub fn written_by_elasticflow(path: &Path) -> bool {
    use std::io::Read;
    let mut head = Vec::with_capacity(4096);
    let Ok(file) = File::open(path) else {
        return false;
    };
    if file.take(4096).read_to_end(&mut head).is_err() {
        return false;
    }
    mcap_library(&head).is_some_and(|lib| lib.starts_with("elasticflow/"))
}

/// The `library` string of the MCAP header record that follows the magic, if `head` holds one.
fn mcap_library(head: &[u8]) -> Option<&str> {
    let u32_at = |at: usize| -> Option<usize> {
        let b = head.get(at..at.checked_add(4)?)?;
        Some(u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
    };
    if !head.starts_with(b"\x89MCAP0\r\n") || head.get(8) != Some(&0x01) {
        return None;
    }
    let profile_at = 17; // magic (8), opcode (1), record length (8)
    let library_at = profile_at + 4 + u32_at(profile_at)?;
    let n = u32_at(library_at)?;
    let start = library_at + 4;
    std::str::from_utf8(head.get(start..start.checked_add(n)?)?).ok()
}

fn io_err(path: &Path, e: impl std::fmt::Display) -> CoreError {
    CoreError::Io {
        arg: "path",
        msg: format!("cannot write MCAP file {}: {e}", path.display()),
    }
}

/// A buffer for one message: one the writer handed back, else a new one. A handed-back buffer
/// that grew past [`POOL_BUFFER_BYTES`] is freed here, by the side that allocated it.
fn take_buffer(pool: &Receiver<Vec<u8>>) -> Vec<u8> {
    while let Ok(buf) = pool.try_recv() {
        if buf.capacity() <= POOL_BUFFER_BYTES {
            return buf;
        }
    }
    Vec::with_capacity(NEW_BUFFER_BYTES)
}

/// Adds `nice` to the calling thread's niceness (Linux: `setpriority` on its own thread id; a
/// thread may always lower its own priority). Best effort: elsewhere, or on failure, nothing.
fn lower_thread_priority(nice: i32) {
    #[cfg(target_os = "linux")]
    if nice > 0 {
        // SAFETY: plain syscalls on the calling thread's own id; no memory is passed.
        unsafe {
            let tid = libc::gettid();
            let now = libc::getpriority(libc::PRIO_PROCESS, tid as libc::id_t);
            let _ = libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, (now + nice).min(19));
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = nice;
}

/// The MCAP writer of `file` with its header written and flushed (the file is a valid, empty
/// MCAP file). Errors: what went wrong, and whether the file should be removed (empty).
fn start_writer(
    file: File,
    options: &LoggerOptions,
    closing: &Arc<AtomicBool>,
) -> std::result::Result<FileWriter, (String, bool)> {
    let mut writer = mcap::WriteOptions::new()
        .compression(options.compression.to_mcap())
        .chunk_size(Some(options.chunk_size))
        .compression_threads(0)
        .emit_message_indexes(options.message_indexes)
        .disable_seeking(true) // chunks are built in memory and reach the file whole
        .library(concat!("elasticflow/", env!("CARGO_PKG_VERSION")))
        .create(DurableFile::new(
            file,
            Arc::clone(closing),
            DURABLE_HOLD_BYTES,
        ))
        .map_err(|e| (mcap_error_text(&e), false))?;
    // the header alone, then the provisional trailer: a valid (empty) MCAP file from here on
    writer.flush().map_err(|e| (mcap_error_text(&e), true))?;
    Ok(writer)
}

impl McapLogger {
    /// Creates (truncates) the file at `path`, writes the MCAP header and starts the writer.
    pub fn create(path: impl AsRef<Path>, options: LoggerOptions) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        if options.flush_every.is_zero() {
            return Err(CoreError::value("flush_every_s", "must be > 0"));
        }
        if options.queue_messages == 0 {
            return Err(CoreError::value("queue_messages", "must be >= 1"));
        }
        if options.queue_bytes == 0 {
            return Err(CoreError::value("queue_bytes", "must be >= 1"));
        }
        if !(0..=19).contains(&options.writer_nice) {
            return Err(CoreError::value("writer_nice", "must be from 0 to 19"));
        }
        if path.is_dir() {
            return Err(io_err(&path, "it is a directory"));
        }
        if let Ok(meta) = std::fs::metadata(&path) {
            // follows links; a device, FIFO or socket is never truncated or written as a log
            if !meta.is_file() {
                return Err(io_err(&path, "it is not a regular file"));
            }
            if !options.overwrite {
                return Err(io_err(
                    &path,
                    "it already exists (pass overwrite=True to replace an earlier ElasticFlow log)",
                ));
            }
            if meta.len() > 0 && !written_by_elasticflow(&path) {
                return Err(io_err(
                    &path,
                    "it exists and is not an MCAP log ElasticFlow wrote, so it is never replaced",
                ));
            }
        }
        let file = File::create(&path).map_err(|e| io_err(&path, describe_io_error(&e)))?;
        let shared = Arc::new(Shared::default());
        let (tx, rx) = mpsc::sync_channel(options.queue_messages);
        let (pool_tx, pool) = mpsc::sync_channel(options.queue_messages.saturating_add(POOL_SLACK));
        let (ready_tx, ready_rx) = mpsc::channel();
        let worker = {
            let shared = Arc::clone(&shared);
            let thread_path = path.clone();
            let options = options.clone();
            std::thread::Builder::new()
                .name("elasticflow-mcap".into())
                .spawn(move || {
                    lower_thread_priority(options.writer_nice);
                    // built on this thread, so every buffer the writer grows or frees is its own
                    let closing = Arc::new(AtomicBool::new(false));
                    let writer = match start_writer(file, &options, &closing) {
                        Ok(w) => w,
                        Err(e) => {
                            let _ = ready_tx.send(Err(e));
                            return;
                        }
                    };
                    let _ = ready_tx.send(Ok(()));
                    let queues = WriterQueues { rx, pool: pool_tx };
                    let flush_every = options.flush_every;
                    writer_loop(writer, queues, flush_every, &shared, &thread_path, &closing)
                })
                .map_err(|e| io_err(&path, format!("cannot start writer thread: {e}")))?
        };
        if let Err((msg, remove)) = ready_rx
            .recv()
            .unwrap_or_else(|_| Err(("the writer thread stopped".into(), false)))
        {
            let _ = worker.join(); // the file is closed when it returns
            if remove {
                let _ = std::fs::remove_file(&path); // empty: not even the header fitted
            }
            return Err(io_err(&path, msg));
        }
        Ok(McapLogger {
            path,
            writer: worker.thread().clone(),
            inner: Mutex::new(Inner {
                tx: Some(tx),
                topics: HashMap::new(),
                pool,
                worker: Some(worker),
            }),
            shared,
            queue_bytes: options.queue_bytes,
            when_full: options.when_full,
        })
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn closed_error(&self, what: &str) -> CoreError {
        CoreError::Closed(format!(
            "McapLogger for {} is closed: cannot {what}",
            self.path.display()
        ))
    }

    fn check_healthy(&self) -> Result<()> {
        match self.shared.error() {
            Some(msg) => Err(CoreError::Io { arg: "path", msg }),
            None => Ok(()),
        }
    }

    /// Serialises `payload` (a JSON object) and queues it on `topic` at log time `t_ns`
    /// (nanoseconds). Returns once queued; never waits on the writer, the disk or a lock the
    /// writer takes. With [`WhenFull::Drop`] a message that finds the queue full is dropped and
    /// counted ([`LoggerStats::dropped`]), not an error. Errors leave everything already logged
    /// intact.
    pub fn log(&self, topic: &str, t_ns: u64, payload: Value) -> Result<()> {
        if topic.is_empty() {
            return Err(CoreError::value("topic", "must be a non-empty string"));
        }
        if !payload.is_object() {
            return Err(CoreError::value(
                "payload",
                "must be a JSON object (a dict, or an array wrapped as {shape, data})",
            ));
        }
        self.check_healthy()?;
        let mut inner = self.lock();
        if inner.tx.is_none() {
            return Err(self.closed_error(&format!("log to topic {topic:?}")));
        }
        if !inner.topics.contains_key(topic) {
            let schema: Arc<[u8]> = infer_schema(&payload).to_string().into_bytes().into();
            let name: Arc<str> = topic.into();
            let cmd = Command::Channel {
                topic: Arc::clone(&name),
                schema: Arc::clone(&schema),
            };
            if let Queued::Full = self.queue(&inner, cmd, 0)? {
                self.shared.dropped.fetch_add(1, Ordering::Relaxed);
                return Ok(()); // the topic is announced with its next message
            }
            let channel = inner.topics.len();
            let entry = Topic {
                channel,
                next: 0,
                _announced: (name, schema),
            };
            inner.topics.insert(topic.to_owned(), entry);
        }
        let mut data = take_buffer(&inner.pool);
        serde_json::to_writer(&mut data, &payload)
            .map_err(|e| CoreError::value("payload", format!("cannot serialise: {e}")))?;
        drop(payload); // freed here, on the side that allocated it
        let Some(t) = inner.topics.get_mut(topic) else {
            return Err(self.closed_error("find the topic's channel"));
        };
        let (channel, sequence) = (t.channel, t.next);
        t.next = t.next.wrapping_add(1); // a dropped message leaves a gap in the sequence
        let bytes = data.len();
        let cmd = Command::Message {
            channel,
            sequence,
            t_ns,
            data,
        };
        match self.queue(&inner, cmd, bytes)? {
            Queued::Yes => self.shared.logged.fetch_add(1, Ordering::Relaxed),
            Queued::Full => self.shared.dropped.fetch_add(1, Ordering::Relaxed),
        };
        Ok(())
    }

    /// Gives `cmd` (holding `bytes` message bytes) to the writer: without waiting, or, with
    /// [`WhenFull::Block`], waiting for room (the lock held, so other loggers wait too).
    fn queue(&self, inner: &Inner, cmd: Command, bytes: usize) -> Result<Queued> {
        let Some(tx) = inner.tx.as_ref() else {
            return Err(self.closed_error("log"));
        };
        let queued = &self.shared.queued_bytes;
        loop {
            let now = queued.load(Ordering::Relaxed);
            if now == 0 || now.saturating_add(bytes) <= self.queue_bytes {
                break;
            }
            if self.when_full == WhenFull::Drop {
                return Ok(Queued::Full);
            }
            if inner.worker.as_ref().is_none_or(|w| w.is_finished()) {
                return Err(self.writer_gone());
            }
            self.writer.unpark();
            std::thread::sleep(Duration::from_micros(200));
        }
        queued.fetch_add(bytes, Ordering::Relaxed);
        let sent = match tx.try_send(cmd) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(_)) if self.when_full == WhenFull::Drop => {
                queued.fetch_sub(bytes, Ordering::Relaxed);
                return Ok(Queued::Full);
            }
            Err(TrySendError::Full(cmd)) => {
                self.writer.unpark();
                tx.send(cmd).map_err(|_| ())
            }
            Err(TrySendError::Disconnected(_)) => Err(()),
        };
        if sent.is_err() {
            queued.fetch_sub(bytes, Ordering::Relaxed);
            return Err(self.writer_gone());
        }
        self.wake_parked_writer();
        Ok(Queued::Yes)
    }

    /// Unparks the writer if it parked for want of messages (it polls while they come).
    fn wake_parked_writer(&self) {
        // pairs with the writer's store of `parked` and fence before its last look at the queue:
        // either it sees what was just queued, or this sees it parked
        fence(Ordering::SeqCst);
        if self.shared.parked.load(Ordering::Relaxed)
            && self.shared.parked.swap(false, Ordering::SeqCst)
        {
            self.writer.unpark();
        }
    }

    /// The queue's sender, for a call that may wait (the lock released meanwhile).
    fn sender(&self, what: &str) -> Result<SyncSender<Command>> {
        let inner = self.lock();
        inner.tx.clone().ok_or_else(|| self.closed_error(what))
    }

    fn writer_gone(&self) -> CoreError {
        CoreError::Io {
            arg: "path",
            msg: self
                .shared
                .error()
                .unwrap_or_else(|| format!("writer thread for {} stopped", self.path.display())),
        }
    }

    /// Writes an MCAP metadata record (`name` -> string map), e.g. the model card of a run.
    /// Never dropped: if the queue is full it waits for room (not a call for a control tick).
    pub fn add_metadata(&self, name: &str, entries: BTreeMap<String, String>) -> Result<()> {
        if name.is_empty() {
            return Err(CoreError::value("name", "must be a non-empty string"));
        }
        self.check_healthy()?;
        let tx = self.sender("add metadata")?;
        let cmd = Command::Metadata {
            name: name.to_owned(),
            entries,
        };
        let sent = tx.send(cmd).map_err(|_| self.writer_gone());
        self.wake_parked_writer();
        sent
    }

    /// Blocks until every message queued before the call is written and handed to the OS.
    pub fn flush(&self) -> Result<()> {
        let (ack_tx, ack_rx) = mpsc::channel();
        let tx = self.sender("flush")?;
        tx.send(Command::Flush(ack_tx))
            .map_err(|_| self.writer_gone())?;
        self.writer.unpark(); // now, not at the next poll
        match ack_rx.recv() {
            Ok(Ok(())) => Ok(()),
            Ok(Err(msg)) => Err(CoreError::Io { arg: "path", msg }),
            Err(_) => Err(self.writer_gone()),
        }
    }

    /// Writes everything queued, the summary and the footer, `fsync`s and stops the writer.
    /// Closing twice is a no-op.
    pub fn close(&self) -> Result<()> {
        let worker = {
            let mut inner = self.lock();
            inner.tx = None; // the writer drains the queue, then finishes the file
            inner.worker.take()
        };
        self.writer.unpark();
        if let Some(w) = worker {
            if w.join().is_err() {
                self.shared.set_error(format!(
                    "writer thread for {} panicked",
                    self.path.display()
                ));
            }
        }
        self.check_healthy()
    }

    /// Whether `close` was called.
    pub fn is_closed(&self) -> bool {
        self.lock().tx.is_none()
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The counters.
    pub fn stats(&self) -> LoggerStats {
        LoggerStats {
            logged: self.shared.logged.load(Ordering::Relaxed),
            written: self.shared.written.load(Ordering::Relaxed),
            flushes: self.shared.flushes.load(Ordering::Relaxed),
            dropped: self.shared.dropped.load(Ordering::Relaxed),
        }
    }
}

impl Drop for McapLogger {
    fn drop(&mut self) {
        let _ = self.close();
    }
}

type FileWriter = mcap::Writer<DurableFile>;

/// Most bytes [`DurableFile`] holds before it writes them out without waiting for a flush.
const DURABLE_HOLD_BYTES: usize = 4 << 20;

/// The provisional end of an MCAP file written after every flush: a `DataEnd` record (CRC 0:
/// not computed), a `Footer` with no summary section (all fields 0) and the magic.
fn provisional_trailer() -> Vec<u8> {
    let mut t = Vec::with_capacity(9 + 4 + 9 + 20 + 8);
    t.push(0x0F); // DataEnd
    t.extend_from_slice(&4u64.to_le_bytes());
    t.extend_from_slice(&0u32.to_le_bytes()); // data_section_crc
    t.push(0x02); // Footer
    t.extend_from_slice(&20u64.to_le_bytes());
    t.extend_from_slice(&[0u8; 20]); // summary_start, summary_offset_start, summary_crc
    t.extend_from_slice(mcap::MAGIC);
    t
}

/// The file under the MCAP writer (which runs with seeking disabled, so it builds each chunk in
/// memory and hands it over whole). Bytes are held until [`Write::flush`] (or until
/// [`DURABLE_HOLD_BYTES`] accumulate, then up to the end of the last complete record), then
/// written at the end of the data in one call followed by [`provisional_trailer`]; the next
/// write starts where that trailer starts. Once `closing` is set (before the writer writes its
/// real summary and footer) no trailer is added, and [`DurableFile::finish`] cuts the file to
/// the real end.
///
/// A failed write (a full disk) puts the provisional trailer back right after the data of the
/// last successful write and cuts off what the failed one left, so the file stays the valid
/// MCAP file it was after that write; every later write fails without touching the file.
struct DurableFile {
    file: File,
    /// Bytes of MCAP data in the file (the provisional trailer, if any, follows them).
    written: u64,
    /// Bytes from the writer not yet in the file.
    held: Vec<u8>,
    /// End (absolute offset) of the last complete record among the bytes written and held.
    record_end: u64,
    /// A write failed: the file is as it was after the last good write; nothing more is written.
    failed: bool,
    /// Most bytes held before whole records are written without waiting for a flush.
    hold_bytes: usize,
    closing: Arc<std::sync::atomic::AtomicBool>,
    trailer: Vec<u8>,
}

impl DurableFile {
    fn new(file: File, closing: Arc<std::sync::atomic::AtomicBool>, hold_bytes: usize) -> Self {
        DurableFile {
            file,
            written: 0,
            held: Vec::with_capacity(1 << 16),
            record_end: mcap::MAGIC.len() as u64, // the records start after the magic
            failed: false,
            hold_bytes,
            closing,
            trailer: provisional_trailer(),
        }
    }

    /// Moves `record_end` over every record (opcode, u64 length, body) now complete in `held`.
    fn advance_record_end(&mut self) {
        let end = self.written + self.held.len() as u64;
        self.record_end = self.record_end.max(self.written);
        while self.record_end + 9 <= end {
            let i = (self.record_end - self.written) as usize;
            let mut len = [0u8; 8];
            len.copy_from_slice(&self.held[i + 1..i + 9]);
            match (self.record_end + 9).checked_add(u64::from_le_bytes(len)) {
                Some(next) if next <= end => self.record_end = next,
                _ => break,
            }
        }
    }

    /// Writes the held bytes up to the absolute offset `upto` (all of them when closing).
    fn write_out(&mut self, upto: u64) -> std::io::Result<()> {
        if self.failed {
            return Err(std::io::Error::other(
                "an earlier write to this file failed",
            ));
        }
        let closing = self.closing.load(Ordering::Acquire);
        let n = if closing {
            self.held.len()
        } else {
            (upto.saturating_sub(self.written) as usize).min(self.held.len())
        };
        if n == 0 && closing {
            return Ok(());
        }
        let rest = self.held.split_off(n);
        if !closing {
            self.held.extend_from_slice(&self.trailer);
        }
        let result = self
            .file
            .seek(SeekFrom::Start(self.written))
            .and_then(|_| self.file.write_all(&self.held));
        self.held = rest;
        if let Err(e) = result {
            self.failed = true;
            self.held = Vec::new();
            self.restore();
            return Err(e);
        }
        self.written += n as u64;
        Ok(())
    }

    /// After a failed write: the file ends with the provisional trailer right after the data
    /// of the last good write, as it did before the failed one. Neither step needs new space:
    /// the cut frees what the failed write took, and the trailer goes where it already was.
    fn restore(&mut self) {
        if self.written == 0 {
            let _ = self.file.set_len(0); // not even the header was written
            return;
        }
        let _ = self.file.set_len(self.written + self.trailer.len() as u64);
        let _ = self
            .file
            .seek(SeekFrom::Start(self.written))
            .and_then(|_| self.file.write_all(&self.trailer));
    }

    /// Writes what is held, cuts off a provisional trailer past the real end and `fsync`s.
    fn finish(mut self) -> std::io::Result<()> {
        self.closing.store(true, Ordering::Release);
        self.write_out(u64::MAX)?;
        self.file.set_len(self.written)?;
        self.file.sync_all()
    }
}

impl Write for DurableFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if self.failed {
            return Err(std::io::Error::other(
                "an earlier write to this file failed",
            ));
        }
        self.held.extend_from_slice(buf);
        if self.held.len() >= self.hold_bytes {
            if self.closing.load(Ordering::Acquire) {
                self.write_out(u64::MAX)?;
            } else {
                // only whole records reach the file, so it stays valid MCAP at every moment
                self.advance_record_end();
                if self.record_end > self.written {
                    self.write_out(self.record_end)?;
                }
            }
        }
        Ok(buf.len())
    }

    /// Called by the MCAP writer at a record boundary (after a chunk, at a flush).
    fn flush(&mut self) -> std::io::Result<()> {
        self.write_out(u64::MAX)?;
        self.record_end = self.written;
        Ok(())
    }
}

impl Seek for DurableFile {
    /// Only reports the position (the writer asks for it; with seeking disabled it never moves).
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        match pos {
            SeekFrom::Current(0) => Ok(self.written + self.held.len() as u64),
            _ => Err(std::io::Error::new(
                std::io::ErrorKind::Unsupported,
                "the MCAP file is written front to back",
            )),
        }
    }
}

struct WriterState {
    channels: Vec<u16>, // mcap channel id of each channel index
    dirty: bool,
    last_flush: Instant,
}

/// The writer's ends of the two queues: commands in, empty buffers back.
struct WriterQueues {
    rx: Receiver<Command>,
    pool: SyncSender<Vec<u8>>,
}

fn write_message(
    w: &mut FileWriter,
    st: &mut WriterState,
    (channel, sequence, t_ns): (usize, u32, u64),
    data: &[u8],
    shared: &Shared,
) -> mcap::McapResult<()> {
    let Some(&channel_id) = st.channels.get(channel) else {
        return Err(mcap::McapError::UnknownChannel(sequence, channel as u16));
    };
    w.write_to_known_channel(
        &mcap::records::MessageHeader {
            channel_id,
            sequence,
            log_time: t_ns,
            publish_time: t_ns,
        },
        data,
    )?;
    st.dirty = true;
    shared.written.fetch_add(1, Ordering::Relaxed);
    Ok(())
}

fn handle(
    w: &mut FileWriter,
    st: &mut WriterState,
    cmd: Command,
    shared: &Shared,
    path: &Path,
) -> mcap::McapResult<()> {
    match cmd {
        Command::Channel { topic, schema } => {
            let schema_id = w.add_schema(&topic, "jsonschema", &schema)?;
            let id = w.add_channel(schema_id, &topic, "json", &BTreeMap::new())?;
            st.channels.push(id);
        }
        Command::Message {
            channel,
            sequence,
            t_ns,
            data,
        } => write_message(w, st, (channel, sequence, t_ns), &data, shared)?,
        Command::Metadata { name, entries } => {
            w.write_metadata(&mcap::records::Metadata {
                name,
                metadata: entries,
            })?;
            st.dirty = true;
        }
        Command::Flush(ack) => {
            st.dirty = false;
            st.last_flush = Instant::now();
            match w.flush() {
                Ok(()) => {
                    shared.flushes.fetch_add(1, Ordering::Relaxed);
                    let _ = ack.send(Ok(()));
                }
                Err(e) => {
                    // the error is set before the caller hears of it, so both say the same
                    shared.set_error(write_error(path, &e));
                    let _ = ack.send(Err(shared.error().unwrap_or_default()));
                }
            }
        }
    }
    Ok(())
}

pub fn describe_io_error(e: &std::io::Error) -> String {
    use std::io::ErrorKind;
    match e.kind() {
        ErrorKind::StorageFull | ErrorKind::QuotaExceeded => "no space left on device".into(),
        _ => e.to_string(),
    }
}

/// An MCAP writer error in words (an I/O error's own text, not the writer's generic wrapper).
fn mcap_error_text(e: &mcap::McapError) -> String {
    match e {
        mcap::McapError::Io(io) => describe_io_error(io),
        other => other.to_string(),
    }
}

/// The one-line error of a failed write to the log at `path`: what went wrong and what the
/// file still holds.
fn write_error(path: &Path, e: &mcap::McapError) -> String {
    let what = mcap_error_text(e);
    format!(
        "cannot write MCAP file {}: {what}; it keeps every message up to the last flush \
         (elasticflow recover-log completes it)",
        path.display()
    )
}

/// How often the writer looks at the queue while messages come: the logging side then never has
/// to wake it (a futex syscall, and on a VM often an inter-processor interrupt) per message.
const POLL: Duration = Duration::from_millis(2);
/// Time without messages after which the writer parks until `log` wakes it.
const IDLE: Duration = Duration::from_millis(200);

fn writer_loop(
    mut w: FileWriter,
    queues: WriterQueues,
    flush_every: Duration,
    shared: &Shared,
    path: &Path,
    closing: &AtomicBool,
) {
    let mut st = WriterState {
        channels: Vec::new(),
        dirty: false,
        last_flush: Instant::now(),
    };
    let fail = |e: &mcap::McapError| shared.set_error(write_error(path, e));
    // after a failure the queue is still drained (nothing written), so loggers never wait and
    // the error is reported by their next call
    let process = |cmd: Command, st: &mut WriterState, w: &mut FileWriter| match cmd {
        Command::Message {
            channel,
            sequence,
            t_ns,
            mut data,
        } => {
            #[cfg(test)]
            let _stalled = shared.stall.lock().unwrap_or_else(|e| e.into_inner());
            if !shared.is_failed() {
                if let Err(e) = write_message(w, st, (channel, sequence, t_ns), &data, shared) {
                    fail(&e);
                }
            }
            shared.queued_bytes.fetch_sub(data.len(), Ordering::Relaxed);
            data.clear();
            let _ = queues.pool.try_send(data); // a full pool: this one is freed here (rare)
        }
        cmd => {
            if let Some(msg) = shared.error() {
                if let Command::Flush(ack) = cmd {
                    let _ = ack.send(Err(msg));
                }
            } else if let Err(e) = handle(w, st, cmd, shared, path) {
                fail(&e);
            }
        }
    };
    let mut last_msg = Instant::now();
    'outer: loop {
        loop {
            match queues.rx.try_recv() {
                Ok(cmd) => {
                    last_msg = Instant::now();
                    process(cmd, &mut st, &mut w);
                }
                Err(TryRecvError::Empty) => break,
                Err(TryRecvError::Disconnected) => break 'outer,
            }
        }
        if st.dirty && st.last_flush.elapsed() >= flush_every && !shared.is_failed() {
            match w.flush() {
                Ok(()) => {
                    shared.flushes.fetch_add(1, Ordering::Relaxed);
                }
                Err(e) => fail(&e),
            }
            st.dirty = false;
            st.last_flush = Instant::now();
        }
        if last_msg.elapsed() < IDLE {
            std::thread::park_timeout(POLL); // flush and close unpark it at once
            continue;
        }
        shared.parked.store(true, Ordering::SeqCst);
        fence(Ordering::SeqCst); // pairs with McapLogger::wake_parked_writer
        match queues.rx.try_recv() {
            Ok(cmd) => {
                shared.parked.store(false, Ordering::SeqCst);
                last_msg = Instant::now();
                process(cmd, &mut st, &mut w);
                continue;
            }
            Err(TryRecvError::Empty) => {}
            Err(TryRecvError::Disconnected) => break,
        }
        let timeout = if st.dirty {
            flush_every.saturating_sub(st.last_flush.elapsed())
        } else {
            Duration::from_secs(3600)
        };
        std::thread::park_timeout(timeout);
        shared.parked.store(false, Ordering::SeqCst);
    }
    if shared.is_failed() {
        return;
    }
    // from here on the writer's own DataEnd, summary and footer end the file
    closing.store(true, Ordering::Release);
    if let Err(e) = w.finish() {
        fail(&e);
        return;
    }
    if let Err(e) = w.into_inner().finish() {
        fail(&mcap::McapError::Io(e));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read_messages(path: &Path) -> Vec<(String, u64, Value)> {
        let data = std::fs::read(path).unwrap();
        mcap::MessageStream::new(&data)
            .unwrap()
            .map(|m| {
                let m = m.unwrap();
                (
                    m.channel.topic.clone(),
                    m.log_time,
                    serde_json::from_slice(&m.data).unwrap(),
                )
            })
            .collect()
    }

    #[test]
    fn round_trips_every_compression() {
        for comp in [
            LogCompression::Zstd,
            LogCompression::Lz4,
            LogCompression::None,
        ] {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("run.mcap");
            let log = McapLogger::create(
                &path,
                LoggerOptions {
                    compression: comp,
                    ..Default::default()
                },
            )
            .unwrap();
            for i in 0..500u64 {
                log.log(
                    "/action",
                    i * 1000,
                    json!({"a": [i as f64, 0.5], "ok": true}),
                )
                .unwrap();
                if i % 10 == 0 {
                    log.log("/event", i * 1000, json!({"what": format!("e{i}")}))
                        .unwrap();
                }
            }
            log.add_metadata("run", BTreeMap::from([("k".into(), "v".into())]))
                .unwrap();
            log.close().unwrap();
            assert!(log.is_closed());
            let msgs = read_messages(&path);
            assert_eq!(msgs.len(), 550, "{comp:?}");
            let actions: Vec<_> = msgs.iter().filter(|m| m.0 == "/action").collect();
            assert_eq!(actions[7].1, 7000);
            assert_eq!(actions[7].2["a"][0], json!(7.0));
            assert_eq!(log.stats().written, 550);
        }
    }

    #[test]
    fn schema_inference() {
        let s = infer_schema(&json!({"x": [1.0, 2.0], "name": "a", "n": null, "o": {"b": true}}));
        assert_eq!(s["type"], "object");
        assert_eq!(
            s["properties"]["x"],
            json!({"type": "array", "items": {"type": "number"}})
        );
        assert_eq!(s["properties"]["name"]["type"], "string");
        assert_eq!(s["properties"]["n"], json!({}));
        assert_eq!(s["properties"]["o"]["properties"]["b"]["type"], "boolean");
    }

    #[test]
    fn bad_calls_are_rejected_without_losing_data() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.mcap");
        let log = McapLogger::create(&path, LoggerOptions::default()).unwrap();
        log.log("/a", 1, json!({"v": 1})).unwrap();
        assert_eq!(log.log("", 2, json!({})).unwrap_err().arg(), Some("topic"));
        assert_eq!(
            log.log("/a", 2, json!([1, 2])).unwrap_err().arg(),
            Some("payload")
        );
        log.log("/a", 3, json!({"v": 3})).unwrap();
        log.flush().unwrap();
        log.close().unwrap();
        assert!(matches!(
            log.log("/a", 4, json!({})),
            Err(CoreError::Closed(_))
        ));
        assert!(matches!(log.flush(), Err(CoreError::Closed(_))));
        log.close().unwrap(); // idempotent
        let msgs = read_messages(&path);
        assert_eq!(msgs.iter().map(|m| m.1).collect::<Vec<_>>(), vec![1, 3]);
    }

    #[test]
    fn unwritable_paths_and_bad_options() {
        let dir = tempfile::tempdir().unwrap();
        let e = McapLogger::create(dir.path(), LoggerOptions::default())
            .err()
            .unwrap();
        assert_eq!(e.arg(), Some("path"));
        let e = McapLogger::create(dir.path().join("missing/x.mcap"), LoggerOptions::default())
            .err()
            .unwrap();
        assert_eq!(e.arg(), Some("path"));
        let opts = LoggerOptions {
            flush_every: Duration::ZERO,
            ..Default::default()
        };
        let e = McapLogger::create(dir.path().join("y.mcap"), opts)
            .err()
            .unwrap();
        assert_eq!(e.arg(), Some("flush_every_s"));
        assert_eq!(
            LogCompression::from_name(Some("gzip")).unwrap_err().arg(),
            Some("compression")
        );
        assert_eq!(
            LogCompression::from_name(None).unwrap(),
            LogCompression::None
        );
    }

    #[test]
    #[cfg(unix)]
    fn devices_are_never_opened_as_logs() {
        let Err(err) = McapLogger::create("/dev/null", LoggerOptions::default()) else {
            panic!("a device was opened as a log");
        };
        assert!(err.to_string().contains("not a regular file"), "{err}");
    }

    #[test]
    fn an_existing_file_is_replaced_only_with_overwrite_and_only_if_it_is_our_log() {
        let with = |overwrite: bool| LoggerOptions {
            overwrite,
            ..Default::default()
        };
        let dir = tempfile::tempdir().unwrap();
        let notes = dir.path().join("notes.mcap");
        std::fs::write(&notes, b"my notes").unwrap();
        for overwrite in [false, true] {
            let Err(err) = McapLogger::create(&notes, with(overwrite)) else {
                panic!("a user's file was replaced (overwrite {overwrite})");
            };
            let want = if overwrite {
                "not an MCAP log ElasticFlow wrote"
            } else {
                "already exists (pass overwrite=True"
            };
            assert!(err.to_string().contains(want), "{err}");
            assert_eq!(std::fs::read(&notes).unwrap(), b"my notes");
        }
        let ours = dir.path().join("run.mcap");
        McapLogger::create(&ours, LoggerOptions::default())
            .unwrap()
            .close()
            .unwrap();
        assert!(written_by_elasticflow(&ours) && !written_by_elasticflow(&notes));
        // our own log, and an empty file (nothing to lose): refused without overwrite,
        // replaced with it
        let empty = dir.path().join("empty.mcap");
        std::fs::write(&empty, b"").unwrap();
        for path in [&ours, &empty] {
            assert!(McapLogger::create(path, with(false)).is_err());
            McapLogger::create(path, with(true))
                .unwrap()
                .close()
                .unwrap();
            assert!(written_by_elasticflow(path));
        }
        // a truncated header is no signature, and reading it never panics
        let head = std::fs::read(&ours).unwrap();
        for n in [0, 8, 9, 20, 30] {
            assert!(mcap_library(&head[..n.min(head.len())]).is_none());
        }
    }

    #[test]
    fn periodic_flush_makes_messages_readable_before_close() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("live.mcap");
        let log = McapLogger::create(
            &path,
            LoggerOptions {
                flush_every: Duration::from_millis(20),
                ..Default::default()
            },
        )
        .unwrap();
        for i in 0..50u64 {
            log.log("/obs", i, json!({"i": i})).unwrap();
        }
        // Without any explicit flush the writer hands the chunk to the OS within ~20 ms.
        let deadline = Instant::now() + Duration::from_secs(5);
        while log.stats().flushes == 0 && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(log.stats().flushes >= 1);
        let data = std::fs::read(&path).unwrap();
        let n = mcap::MessageStream::new(&data)
            .unwrap()
            .take_while(|m| m.is_ok())
            .count();
        assert_eq!(n, 50);
        log.close().unwrap();
    }

    /// Every message and the footer of `data`, failing on any error (a valid MCAP file).
    fn strict_messages(data: &[u8]) -> Vec<u64> {
        mcap::MessageStream::new(data)
            .unwrap()
            .map(|m| m.expect("the file on disk must be valid MCAP").log_time)
            .collect()
    }

    #[test]
    fn the_file_is_valid_mcap_at_every_flush() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("open.mcap");
        let log = McapLogger::create(&path, LoggerOptions::default()).unwrap();
        // Right after creation: a valid, empty file.
        assert!(strict_messages(&std::fs::read(&path).unwrap()).is_empty());
        let mut expected = Vec::new();
        for round in 0..5u64 {
            for i in 0..40u64 {
                let t = round * 100 + i;
                log.log("/obs", t, json!({"i": t})).unwrap();
                expected.push(t);
            }
            log.flush().unwrap();
            // Not closed: the provisional end of file makes it complete, without a summary.
            let data = std::fs::read(&path).unwrap();
            assert_eq!(strict_messages(&data), expected);
            assert!(mcap::Summary::read(&data).unwrap().is_none());
        }
        log.close().unwrap();
        let data = std::fs::read(&path).unwrap();
        assert_eq!(strict_messages(&data), expected);
        let summary = mcap::Summary::read(&data)
            .unwrap()
            .expect("closed files have a summary");
        assert_eq!(summary.stats.unwrap().message_count, expected.len() as u64);
        // No provisional trailer is left after the real footer.
        assert!(data.ends_with(mcap::MAGIC));
        assert_eq!(
            data.windows(mcap::MAGIC.len())
                .filter(|w| *w == mcap::MAGIC)
                .count(),
            2
        );
    }

    /// (log time, sequence) of every message of `path`, in file order.
    fn times_and_sequences(path: &Path) -> Vec<(u64, u32)> {
        let data = std::fs::read(path).unwrap();
        mcap::MessageStream::new(&data)
            .unwrap()
            .map(|m| {
                let m = m.unwrap();
                (m.log_time, m.sequence)
            })
            .collect()
    }

    #[test]
    fn a_stalled_writer_never_holds_the_caller_and_drops_are_counted() {
        // The writer is stuck (as on a hung disk) while a thread logs 500 messages through a
        // queue of 8: every call returns, the messages beyond the queue are dropped and
        // counted, and those queued are all written once the writer moves again.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("stalled.mcap");
        let opts = LoggerOptions {
            queue_messages: 8,
            ..Default::default()
        };
        let log = Arc::new(McapLogger::create(&path, opts).unwrap());
        let stall = log.shared.stall.lock().unwrap();
        let (done_tx, done_rx) = mpsc::channel();
        let logging = {
            let log = Arc::clone(&log);
            std::thread::spawn(move || {
                for i in 0..500u64 {
                    log.log("/a", i, json!({"i": i})).unwrap();
                }
                done_tx.send(()).unwrap();
            })
        };
        let returned = done_rx.recv_timeout(Duration::from_secs(60));
        drop(stall);
        logging.join().unwrap();
        assert!(returned.is_ok(), "log waited for a stalled writer");
        let s = log.stats();
        assert_eq!(s.logged + s.dropped, 500);
        // 8 slots (the topic's channel in one of them unless the writer took it already), and
        // perhaps 1 more message the writer took and stalled on
        assert!((7..=9).contains(&s.logged), "{s:?}");
        log.close().unwrap();
        assert_eq!(log.stats().written, s.logged);
        let got = times_and_sequences(&path);
        assert_eq!(got.len() as u64, s.logged);
        // the sequence numbers are the log times: a dropped message leaves its gap
        assert!(got.iter().all(|&(t, seq)| t == seq as u64), "{got:?}");
        assert_eq!(got.first().map(|m| m.0), Some(0));
    }

    #[test]
    fn a_full_byte_budget_drops_and_a_blocking_logger_keeps_everything() {
        let dir = tempfile::tempdir().unwrap();
        for when_full in [WhenFull::Drop, WhenFull::Block] {
            let path = dir.path().join(format!("{when_full:?}.mcap"));
            let opts = LoggerOptions {
                queue_messages: 1,
                queue_bytes: 1, // one message at a time
                when_full,
                ..Default::default()
            };
            let log = McapLogger::create(&path, opts).unwrap();
            let stall = log.shared.stall.lock().unwrap();
            if when_full == WhenFull::Drop {
                for i in 0..100u64 {
                    log.log("/a", i, json!({"i": i})).unwrap();
                }
            }
            drop(stall);
            for i in 100..2100u64 {
                log.log("/a", i, json!({"i": i, "pad": [0.5, 0.25, 0.125]}))
                    .unwrap();
            }
            log.close().unwrap();
            let s = log.stats();
            let got = times_and_sequences(&path);
            assert_eq!(got.len() as u64, s.written);
            assert_eq!(s.written, s.logged);
            if when_full == WhenFull::Drop {
                assert!(got.iter().all(|&(t, seq)| t == seq as u64));
                assert_eq!(s.logged + s.dropped, 2100);
                assert!(s.dropped >= 98, "{s:?}"); // at most 2 got past the stalled writer
            } else {
                assert_eq!(s.dropped, 0);
                assert_eq!(
                    got,
                    (100..2100u64)
                        .map(|t| (t, t as u32 - 100))
                        .collect::<Vec<_>>()
                );
            }
        }
    }

    #[test]
    fn queue_options_are_checked() {
        let dir = tempfile::tempdir().unwrap();
        for (opts, arg) in [
            (
                LoggerOptions {
                    queue_messages: 0,
                    ..Default::default()
                },
                "queue_messages",
            ),
            (
                LoggerOptions {
                    queue_bytes: 0,
                    ..Default::default()
                },
                "queue_bytes",
            ),
            (
                LoggerOptions {
                    writer_nice: 20,
                    ..Default::default()
                },
                "writer_nice",
            ),
            (
                LoggerOptions {
                    writer_nice: -1,
                    ..Default::default()
                },
                "writer_nice",
            ),
        ] {
            let e = McapLogger::create(dir.path().join("q.mcap"), opts)
                .err()
                .unwrap();
            assert_eq!(e.arg(), Some(arg));
        }
        assert_eq!(WhenFull::from_name("block").unwrap(), WhenFull::Block);
        let e = WhenFull::from_name("wait").unwrap_err();
        assert_eq!(e.arg(), Some("when_full"));
        assert!(e.to_string().contains("\"drop\" or \"block\""), "{e}");
    }

    /// Opcodes of the records in the data section of a closed file, chunks opened.
    fn data_opcodes(data: &[u8]) -> Vec<u8> {
        let mut ops = Vec::new();
        let mut i = mcap::MAGIC.len();
        loop {
            let op = data[i];
            let len = u64::from_le_bytes(data[i + 1..i + 9].try_into().unwrap()) as usize;
            ops.push(op);
            if op == 0x0F {
                return ops; // DataEnd
            }
            i += 9 + len;
        }
    }

    #[test]
    fn message_indexes_are_optional_and_the_writer_can_be_niced() {
        let dir = tempfile::tempdir().unwrap();
        for (message_indexes, writer_nice) in [(false, 0), (true, 10)] {
            let path = dir.path().join(format!("mi{message_indexes}.mcap"));
            let opts = LoggerOptions {
                message_indexes,
                writer_nice,
                ..Default::default()
            };
            let log = McapLogger::create(&path, opts).unwrap();
            for i in 0..50u64 {
                log.log("/a", i, json!({"i": i})).unwrap();
                if i % 10 == 9 {
                    log.flush().unwrap(); // a chunk per flush: 5 chunks
                }
            }
            log.close().unwrap();
            let data = std::fs::read(&path).unwrap();
            let ops = data_opcodes(&data);
            let chunks = ops.iter().filter(|&&op| op == 0x06).count();
            let indexes = ops.iter().filter(|&&op| op == 0x07).count();
            assert_eq!(chunks, 5);
            assert_eq!(indexes, if message_indexes { 5 } else { 0 });
            let summary = mcap::Summary::read(&data).unwrap().unwrap();
            assert_eq!(summary.chunk_indexes.len(), 5);
            assert!(summary
                .chunk_indexes
                .iter()
                .all(|c| c.message_index_offsets.is_empty() != message_indexes));
            let times: Vec<u64> = read_messages(&path).iter().map(|m| m.1).collect();
            assert_eq!(times, (0..50).collect::<Vec<_>>());
        }
    }

    #[test]
    fn many_threads_log_concurrently() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("mt.mcap");
        let log = Arc::new(McapLogger::create(&path, LoggerOptions::default()).unwrap());
        let handles: Vec<_> = (0..4)
            .map(|t| {
                let log = Arc::clone(&log);
                std::thread::spawn(move || {
                    for i in 0..250u64 {
                        log.log(&format!("/t{t}"), i, json!({"i": i})).unwrap();
                    }
                })
            })
            .collect();
        for h in handles {
            h.join().unwrap();
        }
        log.close().unwrap();
        let msgs = read_messages(&path);
        assert_eq!(msgs.len(), 1000);
        for t in 0..4 {
            let seq: Vec<u64> = msgs
                .iter()
                .filter(|m| m.0 == format!("/t{t}"))
                .map(|m| m.1)
                .collect();
            assert_eq!(seq, (0..250).collect::<Vec<_>>());
        }
    }

    #[test]
    fn held_bytes_reach_the_file_as_whole_records() {
        // The data records of a real log, handed to a DurableFile in 7-byte pieces that cut
        // through every record, with a hold limit of 100 bytes: after every piece the file on
        // disk is valid MCAP (as a SIGKILL would leave it), holding a growing prefix.
        let dir = tempfile::tempdir().unwrap();
        let src = dir.path().join("src.mcap");
        let log = McapLogger::create(
            &src,
            LoggerOptions {
                compression: LogCompression::None,
                chunk_size: 400,
                ..Default::default()
            },
        )
        .unwrap();
        for i in 0..60u64 {
            log.log("/a", i, json!({"i": i, "pad": "p".repeat(i as usize)}))
                .unwrap();
        }
        log.close().unwrap();
        let data = std::fs::read(&src).unwrap();
        let mut end = mcap::MAGIC.len();
        while data[end] != 0x0F {
            let mut len = [0u8; 8];
            len.copy_from_slice(&data[end + 1..end + 9]);
            end += 9 + u64::from_le_bytes(len) as usize;
        }
        let path = dir.path().join("held.mcap");
        let closing = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let mut f = DurableFile::new(File::create(&path).unwrap(), closing, 100);
        let mut seen = 0;
        for piece in data[..end].chunks(7) {
            f.write_all(piece).unwrap();
            let on_disk = std::fs::read(&path).unwrap();
            if !on_disk.is_empty() {
                let got = strict_messages(&on_disk);
                assert!(got.len() >= seen);
                assert_eq!(got, (0..got.len() as u64).collect::<Vec<_>>());
                seen = got.len();
            }
        }
        f.flush().unwrap();
        assert_eq!(strict_messages(&std::fs::read(&path).unwrap()).len(), 60);
    }

    /// A real 2 MB file system that fills up (tmpfs; needs root), unmounted on drop.
    struct FullDisk {
        dir: tempfile::TempDir,
    }

    impl FullDisk {
        fn mount() -> Option<FullDisk> {
            let dir = tempfile::tempdir().ok()?;
            let ok = std::process::Command::new("mount")
                .args(["-t", "tmpfs", "-o", "size=2m", "tmpfs"])
                .arg(dir.path())
                .output()
                .map(|o| o.status.success())
                .unwrap_or(false);
            if !ok {
                eprintln!("skipped: cannot mount a tmpfs (needs root)");
            }
            ok.then_some(FullDisk { dir })
        }
    }

    impl Drop for FullDisk {
        fn drop(&mut self) {
            let _ = std::process::Command::new("umount")
                .arg("-l")
                .arg(self.dir.path())
                .output();
        }
    }

    #[test]
    fn a_full_disk_keeps_the_last_flushed_prefix_and_names_the_file() {
        let Some(disk) = FullDisk::mount() else {
            return;
        };
        for comp in [LogCompression::None, LogCompression::Zstd] {
            let path = disk.dir.path().join(format!("full-{comp:?}.mcap"));
            let log = McapLogger::create(
                &path,
                LoggerOptions {
                    compression: comp,
                    chunk_size: 50_000,
                    ..Default::default()
                },
            )
            .unwrap();
            let mut flushed = 0u64; // messages logged before the last flush that succeeded
            let mut seed = 1u64;
            let err = (0..1_000_000u64)
                .find_map(|i| {
                    // incompressible text, so zstd fills the disk as well
                    let text: String = (0..64)
                        .map(|_| {
                            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
                            char::from(b'a' + (seed >> 59) as u8)
                        })
                        .collect();
                    if let Err(e) = log.log("/a", i, json!({"i": i, "t": text})) {
                        return Some(e);
                    }
                    if i % 100 == 99 {
                        match log.flush() {
                            Ok(()) => flushed = i + 1,
                            Err(e) => return Some(e),
                        }
                    }
                    None
                })
                .expect("the disk filled up");
            let msg = err.to_string();
            assert!(msg.contains(&path.display().to_string()), "{msg}");
            assert!(msg.contains("no space left on device"), "{msg}");
            assert!(!msg.contains('\n'), "{msg}");
            assert_eq!(log.close().unwrap_err().to_string(), msg);
            assert!(flushed > 0);
            let got = strict_messages(&std::fs::read(&path).unwrap());
            assert!(got.len() as u64 >= flushed, "{} < {flushed}", got.len());
            assert_eq!(got, (0..got.len() as u64).collect::<Vec<_>>());
            // the next log has the space this one leaves
            std::fs::remove_file(&path).unwrap();
        }
    }

    #[test]
    fn a_log_that_cannot_start_on_a_full_disk_is_an_error() {
        let Some(disk) = FullDisk::mount() else {
            return;
        };
        let filler = disk.dir.path().join("filler");
        let mut f = File::create(&filler).unwrap();
        let block = vec![7u8; 1 << 16];
        while f.write_all(&block).is_ok() {}
        while f.write_all(&block[..1]).is_ok() {}
        drop(f);
        let path = disk.dir.path().join("x.mcap");
        let Err(err) = McapLogger::create(&path, LoggerOptions::default()) else {
            panic!("a log started on a full disk");
        };
        let msg = err.to_string();
        assert!(msg.contains("no space left on device"), "{msg}");
        assert!(!path.exists());
    }
}

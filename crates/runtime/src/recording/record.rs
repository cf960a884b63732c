//! The recording format: one file per topic, `<run dir>/record/<topic>.bin`, written by the
//! recorder process (`crate::processes::recorder`) and read by `obsloop replay`, `export` and `plot`.
//!
//! A file is a [`FileHeader`] ([`HEADER_LEN`] bytes, little-endian fields) followed by
//! fixed-size records: the receive time (CLOCK_MONOTONIC ns, `u64`) and the payload's raw bytes
//! (the [`Plain`] message as it travelled, native byte order). Fixed sizes make a record's
//! offset a multiplication.
//!
//! The header says whether the file is whole: the recorder rewrites it in place when it closes
//! the file (no new disk space needed, so this works on a full disk too) with the count of
//! records in it and of samples it could not write. A restarted recorder appends to the files
//! of the instance before it, after a gap marker record ([`GAP_MARK`] as its receive time).
//! [`Recording::not_whole`] turns all of this into the reason a recording cannot be trusted
//! whole, naming the tick.
//!
//! Beside the files, `meta.json` ([`RecordMeta`]) and `scenario.toml` (the text the run
//! loaded) say how to rebuild the run's stages exactly.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom, Write};
use std::marker::PhantomData;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use obsloop_core::error::Error;

use crate::wire::message::Message;
use crate::wire::msg::{
    CONTRACT_VERSION, ControlMsg, EstimateMsg, GainStatusMsg, GainsMsg, Header, MeasurementMsg,
    Plain, StateMsg, Values, type_name,
};
use crate::wire::topics::Topic;

/// The start of every record file.
pub const MAGIC: [u8; 8] = *b"OBSLREC\0";
/// This module's layout of a file (header and records); the payloads have their own
/// [`CONTRACT_VERSION`].
/// 2: the header's closing fields and the gap marker.
pub const FORMAT_VERSION: u32 = 2;
/// Bytes of the payload type name field (zero-padded).
pub const TYPE_NAME_LEN: usize = 64;
/// Bytes of the file header.
pub const HEADER_LEN: usize = 8 + 4 * 4 + 8 + 8 + 2 * 4 + 2 * 8 + TYPE_NAME_LEN;
/// The receive time of a gap marker: a record (zero payload) that a restarted recorder writes
/// before its first sample; what the killed instance had not yet written is missing there.
pub const GAP_MARK: u64 = u64::MAX;
/// The recorder's write buffer per topic: records go to the file one buffer at a time.
pub const WRITE_BUFFER: usize = 64 * 1024;
pub use crate::run_dir::{META_FILE, RECORD_DIR, SCENARIO_FILE, topic_path};

/// What a record file says about itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FileHeader {
    /// [`FORMAT_VERSION`] of the writer.
    pub format_version: u32,
    /// The payloads' [`CONTRACT_VERSION`].
    pub contract_version: u32,
    /// Bytes of one payload.
    pub payload_size: u32,
    /// 8 (receive time) + `payload_size`.
    pub record_size: u32,
    /// [`obsloop_core::scenario::text_hash`] of the scenario the run loaded.
    pub scenario_hash: u64,
    /// The run's tick period, in ns.
    pub period_ns: u64,
    /// 1 once the recorder closed the file; 0 while it is being written (or was, when the
    /// recorder was killed).
    pub closed: u32,
    /// Gap markers in the file (recorder restarts).
    pub gaps: u32,
    /// Samples in the file, gap markers not counted (set on closing).
    pub records: u64,
    /// Samples received but never written (a write error), set on closing.
    pub unwritten: u64,
    /// The payload's iceoryx2 type name, zero-padded.
    pub type_name: [u8; TYPE_NAME_LEN],
}

impl FileHeader {
    /// The header of a file of `T` payloads.
    pub fn of<T: Plain>(scenario_hash: u64, period_ns: u64) -> Self {
        let mut name = [0u8; TYPE_NAME_LEN];
        let t = type_name::<T>().as_bytes();
        let len = t.len().min(TYPE_NAME_LEN);
        name[..len].copy_from_slice(&t[..len]);
        Self {
            format_version: FORMAT_VERSION,
            contract_version: CONTRACT_VERSION,
            payload_size: size_of::<T>() as u32,
            record_size: (8 + size_of::<T>()) as u32,
            scenario_hash,
            period_ns,
            closed: 0,
            gaps: 0,
            records: 0,
            unwritten: 0,
            type_name: name,
        }
    }

    /// Both describe files of the same stream (payload, contract, scenario and period): the
    /// closing fields may differ.
    pub fn same_stream(&self, other: &Self) -> bool {
        let key = |h: &Self| {
            let mut h = *h;
            (h.closed, h.gaps, h.records, h.unwritten) = (0, 0, 0, 0);
            h
        };
        key(self) == key(other)
    }

    /// The payload's type name as text (`?` if it is not UTF-8).
    pub fn type_name(&self) -> &str {
        let end = self.type_name.iter().position(|&b| b == 0);
        core::str::from_utf8(&self.type_name[..end.unwrap_or(TYPE_NAME_LEN)]).unwrap_or("?")
    }

    /// The header's bytes as they stand at the start of the file.
    pub fn encode(&self) -> [u8; HEADER_LEN] {
        let mut b = [0u8; HEADER_LEN];
        b[..8].copy_from_slice(&MAGIC);
        b[8..12].copy_from_slice(&self.format_version.to_le_bytes());
        b[12..16].copy_from_slice(&self.contract_version.to_le_bytes());
        b[16..20].copy_from_slice(&self.payload_size.to_le_bytes());
        b[20..24].copy_from_slice(&self.record_size.to_le_bytes());
        b[24..32].copy_from_slice(&self.scenario_hash.to_le_bytes());
        b[32..40].copy_from_slice(&self.period_ns.to_le_bytes());
        b[40..44].copy_from_slice(&self.closed.to_le_bytes());
        b[44..48].copy_from_slice(&self.gaps.to_le_bytes());
        b[48..56].copy_from_slice(&self.records.to_le_bytes());
        b[56..64].copy_from_slice(&self.unwritten.to_le_bytes());
        b[64..].copy_from_slice(&self.type_name);
        b
    }

    /// Reads a header; `None` if the bytes are too short or do not start with [`MAGIC`].
    pub fn decode(b: &[u8]) -> Option<Self> {
        if b.len() < HEADER_LEN || b[..8] != MAGIC {
            return None;
        }
        let u32_at = |i: usize| u32::from_le_bytes(b[i..i + 4].try_into().unwrap_or_default());
        let u64_at = |i: usize| u64::from_le_bytes(b[i..i + 8].try_into().unwrap_or_default());
        let mut type_name = [0u8; TYPE_NAME_LEN];
        type_name.copy_from_slice(&b[64..HEADER_LEN]);
        Some(Self {
            format_version: u32_at(8),
            contract_version: u32_at(12),
            payload_size: u32_at(16),
            record_size: u32_at(20),
            scenario_hash: u64_at(24),
            period_ns: u64_at(32),
            closed: u32_at(40),
            gaps: u32_at(44),
            records: u64_at(48),
            unwritten: u64_at(56),
            type_name,
        })
    }
}

/// The bytes of a payload.
#[inline]
pub fn bytes_of<T: Plain>(msg: &T) -> &[u8] {
    // SAFETY: `Plain` types have no padding, so all `size_of::<T>()` bytes are initialised.
    unsafe { core::slice::from_raw_parts((msg as *const T).cast::<u8>(), size_of::<T>()) }
}

/// A payload from its bytes. Panics unless `b.len() == size_of::<T>()` (callers check it).
pub fn from_bytes<T: Plain>(b: &[u8]) -> T {
    assert_eq!(b.len(), size_of::<T>(), "record payload size");
    // SAFETY: the length is checked, and any byte pattern is a valid `Plain` value.
    unsafe { core::ptr::read_unaligned(b.as_ptr().cast::<T>()) }
}

/// Appends records of one topic to its file through a fixed buffer: pushing never allocates,
/// and the file is written one full buffer at a time. The first write error stops the writer
/// for good (it is kept in [`Writer::error`]); pushes after it only count. [`Writer::close`]
/// writes the counts into the header.
pub struct Writer<T: Plain> {
    file: Option<File>,
    buf: Box<[u8]>,
    len: usize,
    path: PathBuf,
    header: FileHeader,
    /// Bytes in the file (header and whole records).
    end: u64,
    /// Samples never written by the instances before this one (from an appended file).
    unwritten_before: u64,
    /// Samples handed to the writer while it was healthy (with those already in an appended
    /// file).
    pub records: u64,
    /// Samples in the file.
    pub written: u64,
    /// Samples pushed after the writer stopped.
    pub dropped: u64,
    /// The first write error, which stopped the writer.
    pub error: Option<String>,
    _t: PhantomData<T>,
}

/// Writes as much of `bytes` as the file takes: the bytes written, and the error that stopped
/// it.
fn write_counted(f: &mut File, bytes: &[u8]) -> (usize, Option<std::io::Error>) {
    let mut done = 0;
    while done < bytes.len() {
        match f.write(&bytes[done..]) {
            Ok(0) => return (done, Some(std::io::ErrorKind::WriteZero.into())),
            Ok(k) => done += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return (done, Some(e)),
        }
    }
    (done, None)
}

/// A record that is a gap marker.
fn is_gap(record: &[u8]) -> bool {
    record[..8] == GAP_MARK.to_ne_bytes()
}

impl<T: Plain> Writer<T> {
    /// Creates `path` and writes its header; or, when `path` already holds records of this
    /// stream, appends to it after a gap marker (a restarted recorder: the launcher clears the
    /// recording at a run's start, so an existing file is this run's). A failure leaves the
    /// writer stopped, not an error (recording is never allowed to stop the loop).
    pub fn create(path: &Path, header: &FileHeader) -> Self {
        if let Some(w) = Self::append(path, header) {
            return w;
        }
        match File::create(path) {
            Ok(f) => Self::on_file(f, path, header),
            Err(e) => {
                let mut w = Self::on_file_opt(None, path, header);
                w.error = Some(format!("create {}: {e}", path.display()));
                w
            }
        }
    }

    /// A writer on an open file (tests use `/dev/full`).
    pub fn on_file(file: File, path: &Path, header: &FileHeader) -> Self {
        let mut w = Self::on_file_opt(Some(file), path, header);
        w.write_out(&header.encode());
        w
    }

    fn on_file_opt(file: Option<File>, path: &Path, header: &FileHeader) -> Self {
        let record = 8 + size_of::<T>();
        Self {
            file,
            buf: vec![0u8; WRITE_BUFFER.max(record) / record * record].into_boxed_slice(),
            len: 0,
            path: path.to_path_buf(),
            header: *header,
            end: 0,
            unwritten_before: 0,
            records: 0,
            written: 0,
            dropped: 0,
            error: None,
            _t: PhantomData,
        }
    }

    /// Continues `path` if it holds records of `header`'s stream: a partial record the killed
    /// instance left at the end is cut off (its sample is in the gap), a gap marker follows the
    /// whole records, and the header is marked open again. `None` if `path` holds no such file.
    fn append(path: &Path, header: &FileHeader) -> Option<Self> {
        let mut f = File::options().read(true).write(true).open(path).ok()?;
        let mut data = Vec::new();
        f.read_to_end(&mut data).ok()?;
        let old = FileHeader::decode(&data).filter(|h| h.same_stream(header))?;
        let record = 8 + size_of::<T>();
        let body = data[HEADER_LEN..].chunks_exact(record);
        let whole = body.len();
        let marks = body.filter(|r| is_gap(r)).count();
        let end = (HEADER_LEN + whole * record) as u64;
        let cut = f.set_len(end).and_then(|()| f.seek(SeekFrom::Start(end)));
        let mut w = Self::on_file_opt(Some(f), path, header);
        (w.end, w.unwritten_before) = (end, old.unwritten);
        w.records = (whole - marks) as u64;
        w.written = w.records;
        w.header.gaps = marks as u32 + 1;
        if let Err(e) = cut {
            w.stop(e);
            return Some(w);
        }
        let mut mark = vec![0u8; record];
        mark[..8].copy_from_slice(&GAP_MARK.to_ne_bytes());
        w.write_out(&mark);
        w.write_header();
        Some(w)
    }

    /// Appends one record (receive time, payload).
    #[inline]
    pub fn push(&mut self, recv_ns: u64, msg: &T) {
        if self.error.is_some() {
            self.dropped += 1;
            return;
        }
        let record = 8 + size_of::<T>();
        if self.len + record > self.buf.len() {
            self.flush();
            if self.error.is_some() {
                self.dropped += 1;
                return;
            }
        }
        let at = self.len;
        self.buf[at..at + 8].copy_from_slice(&recv_ns.to_ne_bytes());
        self.buf[at + 8..at + record].copy_from_slice(bytes_of(msg));
        self.len += record;
        self.records += 1;
    }

    /// Writes the buffered records to the file. A write cut short is cut back to the last whole
    /// record, so the file always ends on a record boundary.
    pub fn flush(&mut self) {
        let len = std::mem::take(&mut self.len);
        let record = 8 + size_of::<T>();
        let Some(f) = self.file.as_mut().filter(|_| self.error.is_none()) else {
            return;
        };
        let (done, err) = write_counted(f, &self.buf[..len]);
        self.written += (done / record) as u64;
        self.end += (done - done % record) as u64;
        if let Some(e) = err {
            if done % record != 0 {
                let _ = f.set_len(self.end);
            }
            self.stop(e);
        }
    }

    /// Flushes, then rewrites the header in place (no new disk space) as closed, with the
    /// samples in the file and those never written.
    pub fn close(&mut self) {
        self.flush();
        self.header.closed = 1;
        self.header.records = self.written;
        self.header.unwritten = self.unwritten_before + self.records - self.written + self.dropped;
        self.write_header();
    }

    fn write_header(&mut self) {
        let Some(f) = &self.file else { return };
        if let Err(e) = f.write_all_at(&self.header.encode(), 0) {
            self.stop(e);
        }
    }

    fn write_out(&mut self, bytes: &[u8]) {
        let Some(f) = self.file.as_mut().filter(|_| self.error.is_none()) else {
            return;
        };
        let (done, err) = write_counted(f, bytes);
        self.end += done as u64;
        if let Some(e) = err {
            self.stop(e);
        }
    }

    /// Recorder restarts marked in the file.
    pub fn gaps(&self) -> u64 {
        u64::from(self.header.gaps)
    }

    /// Keeps the first error; the file stays open so that [`Writer::close`] can still mark it.
    fn stop(&mut self, e: std::io::Error) {
        if self.error.is_none() {
            self.error = Some(format!("write {}: {e}", self.path.display()));
        }
    }
}

/// One topic's records as read back.
#[derive(Debug, Clone)]
pub struct Recording<T> {
    /// The file's header.
    pub header: FileHeader,
    /// `(receive time ns, payload)`, in the order received, gap markers left out.
    pub samples: Vec<(u64, T)>,
    /// Where gap markers stood: each is the index in `samples` of the first sample after one.
    pub gaps: Vec<usize>,
    /// Bytes of a partial last record, dropped.
    pub truncated_bytes: usize,
}

/// Reads `path`, checking that it holds `T` payloads of this contract and format.
pub fn read<T: Plain>(path: &Path) -> Result<Recording<T>, Error> {
    let name = path.display();
    let data = std::fs::read(path).map_err(|e| Error::Input(format!("cannot read {name}: {e}")))?;
    let header = FileHeader::decode(&data)
        .ok_or_else(|| Error::Input(format!("{name}: not an obsloop record file (bad magic)")))?;
    let expected = FileHeader::of::<T>(header.scenario_hash, header.period_ns);
    let bad = |what: &str, got: String, want: String| {
        Error::Input(format!("{name}: {what} is {got}, expected {want}"))
    };
    if header.format_version != FORMAT_VERSION {
        let (g, w) = (header.format_version, FORMAT_VERSION);
        return Err(bad("format version", g.to_string(), w.to_string()));
    }
    if header.contract_version != CONTRACT_VERSION {
        let (g, w) = (header.contract_version, CONTRACT_VERSION);
        return Err(bad(
            "message contract version",
            g.to_string(),
            w.to_string(),
        ));
    }
    if header.type_name != expected.type_name {
        let (g, w) = (header.type_name(), expected.type_name());
        return Err(bad("payload type", format!("`{g}`"), format!("`{w}`")));
    }
    if (header.payload_size, header.record_size) != (expected.payload_size, expected.record_size) {
        let g = format!("{} / {}", header.payload_size, header.record_size);
        let w = format!("{} / {}", expected.payload_size, expected.record_size);
        return Err(bad("payload / record size", g, w));
    }
    let record = header.record_size as usize;
    let body = &data[HEADER_LEN..];
    let (mut samples, mut gaps) = (Vec::new(), Vec::new());
    for r in body.chunks_exact(record) {
        if is_gap(r) {
            gaps.push(samples.len());
            continue;
        }
        let t = u64::from_ne_bytes(r[..8].try_into().unwrap_or_default());
        samples.push((t, from_bytes::<T>(&r[8..])));
    }
    Ok(Recording {
        header,
        samples,
        gaps,
        truncated_bytes: body.len() % record,
    })
}

impl<T: Payload> Recording<T> {
    /// The key ([`Payload::KEY`]) of sample `i`.
    fn key_at(&self, i: usize) -> String {
        format!("{} {}", T::KEY, self.samples[i].1.key())
    }

    fn last(&self) -> String {
        match self.samples.len() {
            0 => "no sample in it".into(),
            n => format!("its last sample is {}", self.key_at(n - 1)),
        }
    }

    /// Why these records are not the whole stream the recorder received, naming the tick (or
    /// gain version) where they stop being so; `None` when they are.
    pub fn not_whole(&self) -> Option<String> {
        let h = &self.header;
        let n = self.samples.len() as u64;
        if h.closed != 1 {
            let why = "the recorder never closed it (killed, or stopped before its end)";
            return Some(format!("{why}: {}", self.last()));
        }
        if let Some(&i) = self.gaps.first() {
            let before = i
                .checked_sub(1)
                .map_or("its start".into(), |b| self.key_at(b));
            let after = self
                .samples
                .get(i)
                .map_or("its end".into(), |_| self.key_at(i));
            return Some(format!(
                "the recorder restarted: nothing recorded between {before} and {after} \
                 ({} restart(s))",
                self.gaps.len()
            ));
        }
        if n != h.records {
            let s = &self.samples;
            let w = h.records;
            return Some(
                match (1..s.len()).find(|&i| s[i].1.key() <= s[i - 1].1.key()) {
                    Some(i) => format!(
                        "{n} samples, the recorder wrote {w}: {} is recorded twice or out of order",
                        self.key_at(i)
                    ),
                    None if n < w => {
                        format!("cut: {n} of the {w} samples written, {}", self.last())
                    }
                    None => format!(
                        "{n} samples, the recorder wrote {w}: extra after {}",
                        self.last()
                    ),
                },
            );
        }
        if h.unwritten > 0 {
            return Some(format!(
                "truncated: {} samples never written (a write error, e.g. a full disk), {}",
                h.unwritten,
                self.last()
            ));
        }
        (self.truncated_bytes > 0).then(|| {
            let b = self.truncated_bytes;
            format!("{b} bytes of a partial record at its end, {}", self.last())
        })
    }
}

/// `record/meta.json`: what the recorder knew of the run when it started.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordMeta {
    /// [`FORMAT_VERSION`] of the recorder.
    pub format_version: u32,
    /// The payloads' [`CONTRACT_VERSION`].
    pub contract_version: u32,
    /// The run's id.
    pub run_id: String,
    /// The scenario as given (`--scenario`); its text is `scenario.toml` beside this file.
    pub scenario: String,
    /// [`obsloop_core::scenario::text_hash`] of `scenario.toml`.
    pub scenario_hash: u64,
    /// The loop rate, in Hz.
    pub rate_hz: f64,
    /// The tick period, in ns.
    pub period_ns: u64,
    /// Ticks of the run.
    pub ticks: u64,
    /// The run's noise seed.
    pub seed: u64,
}

/// The sizes a recording's columns are named by: states, inputs, outputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dims {
    /// States `n`.
    pub n: usize,
    /// Inputs `p`.
    pub p: usize,
    /// Outputs `m`.
    pub m: usize,
}

/// A payload as rows of a table: column names and cells, one row per sample (`obsloop export`).
pub trait Payload: Plain + Message {
    /// The topic it is recorded from: the one [`Message::TOPIC`] that carries it (a payload
    /// without one, telemetry, fails to compile as a `Payload`).
    const RECORDED: Topic = match <Self as Message>::TOPIC {
        Some(t) => t,
        None => panic!("a recorded payload travels on one topic"),
    };
    /// What [`Payload::key`] is, to name a sample in a message.
    const KEY: &'static str = "tick";
    /// What orders a topic's samples: the loop's tick (its header's `seq`).
    fn key(&self) -> u64 {
        self.stamp().map_or(0, |h| h.seq)
    }
    /// When the sender published it (CLOCK_MONOTONIC ns), for the payloads that say.
    fn t_pub_ns(&self) -> Option<u64> {
        self.stamp().map(|h| h.t_pub_ns)
    }
    /// The column names at sizes `d`.
    fn columns(d: Dims) -> Vec<String>;
    /// Appends this sample's cells to `out`, one per column.
    fn cells(&self, d: Dims, out: &mut Vec<String>);
}

const HEADER_COLUMNS: [&str; 7] = [
    "seq",
    "t_tick_ns",
    "t_sample_ns",
    "t_pub_ns",
    "t_prev_pub_ns",
    "period_ns",
    "flags",
];

fn header_cells(h: &Header, out: &mut Vec<String>) {
    let v = [
        h.seq,
        h.t_tick_ns,
        h.t_sample_ns,
        h.t_pub_ns,
        h.t_prev_pub_ns,
        h.period_ns,
        u64::from(h.flags),
    ];
    out.extend(v.iter().map(u64::to_string));
}

/// `name0 .. name{k-1}`.
fn named(out: &mut Vec<String>, name: &str, k: usize) {
    out.extend((0..k).map(|i| format!("{name}{i}")));
}

/// `k` cells: the value, or empty past the vector's length. `{:?}` prints the shortest text
/// that reads back to the same `f64`.
fn value_cells(v: &Values, k: usize, out: &mut Vec<String>) {
    let s = v.as_slice();
    out.extend((0..k).map(|i| s.get(i).map_or(String::new(), |x| format!("{x:?}"))));
}

/// A loop payload: the header's columns, then its vectors, then its scalars.
macro_rules! loop_payload {
    ($t:ty, [$(($field:ident, $name:literal, $dim:ident)),*] $(, $scalar:ident)*) => {
        impl Payload for $t {
            fn columns(d: Dims) -> Vec<String> {
                let mut c: Vec<String> = HEADER_COLUMNS.iter().map(|s| s.to_string()).collect();
                $(named(&mut c, $name, d.$dim);)*
                $(c.push(stringify!($scalar).into());)*
                c
            }
            fn cells(&self, d: Dims, out: &mut Vec<String>) {
                header_cells(&self.h, out);
                $(value_cells(&self.$field, d.$dim, out);)*
                $(out.push(format!("{:?}", self.$scalar));)*
            }
        }
    };
}

loop_payload!(StateMsg, [(x, "x", n), (u_applied, "u_applied", p)]);
loop_payload!(MeasurementMsg, [(y, "y", m), (u_applied, "u_applied", p)]);
loop_payload!(
    EstimateMsg,
    [(x_hat, "xhat", n), (sigma, "sigma", n)],
    obs_lambda_min,
    obs_lambda_min_rel,
    obs_cond
);
loop_payload!(ControlMsg, [(u, "u", p)], gain_version);

impl Payload for GainsMsg {
    const KEY: &'static str = "version";
    fn key(&self) -> u64 {
        self.version
    }
    fn t_pub_ns(&self) -> Option<u64> {
        Some(self.t_pub_ns)
    }
    fn columns(d: Dims) -> Vec<String> {
        let mut c: Vec<String> = ["version", "t_pub_ns", "inputs"].map(String::from).into();
        for j in 1..=4 {
            named(&mut c, &format!("k{j}_"), d.p);
        }
        c
    }
    fn cells(&self, d: Dims, out: &mut Vec<String>) {
        out.extend([self.version, self.t_pub_ns, u64::from(self.inputs)].map(|v| v.to_string()));
        for list in &self.k {
            out.extend(list[..d.p.min(list.len())].iter().map(|x| format!("{x:?}")));
        }
    }
}

impl Payload for GainStatusMsg {
    fn key(&self) -> u64 {
        self.tick
    }
    fn columns(_: Dims) -> Vec<String> {
        [
            "active_version",
            "max_seen_version",
            "version",
            "outcome",
            "tick",
            "latency_ns",
            "reason",
        ]
        .map(String::from)
        .into()
    }
    fn cells(&self, _: Dims, out: &mut Vec<String>) {
        let outcome = self
            .outcome()
            .map_or(self.outcome.to_string(), |o| o.label().to_string());
        out.extend([
            self.active_version.to_string(),
            self.max_seen_version.to_string(),
            self.version.to_string(),
            outcome,
            self.tick.to_string(),
            self.latency_ns.to_string(),
            csv_quoted(self.reason()),
        ]);
    }
}

/// A CSV cell: quoted, with inner quotes doubled, when it holds a comma, quote or newline.
pub fn csv_quoted(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn payloads_have_no_implicit_padding() {
        // Each size is the sum of its fields' sizes: no byte is uninitialised padding.
        let header = 6 * 8 + 2 * 4;
        let values = 4 + 4 + 8 * crate::wire::msg::MAX_DIM;
        assert_eq!(size_of::<Header>(), header);
        assert_eq!(size_of::<Values>(), values);
        assert_eq!(size_of::<StateMsg>(), header + 2 * values);
        assert_eq!(size_of::<MeasurementMsg>(), header + 2 * values);
        assert_eq!(size_of::<EstimateMsg>(), header + 2 * values + 3 * 8);
        assert_eq!(size_of::<ControlMsg>(), header + values + 8);
        assert_eq!(
            size_of::<GainsMsg>(),
            8 + 8 + 4 + 4 + 4 * 8 * crate::wire::msg::MAX_DIM
        );
        let status = 3 * 8 + 2 * 4 + 2 * 8 + crate::wire::msg::REASON_LEN;
        assert_eq!(size_of::<GainStatusMsg>(), status);
    }

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("obsloop-record-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d.join("control.bin")
    }

    #[test]
    fn records_read_back_bit_for_bit_and_a_partial_tail_is_dropped() {
        let path = tmp("roundtrip");
        let header = FileHeader::of::<ControlMsg>(0xfeed, 5_000_000);
        let mut w = Writer::<ControlMsg>::create(&path, &header);
        let mut sent = Vec::new();
        // More than one buffer's worth, so full-buffer writes are exercised.
        for k in 0..1000u64 {
            let mut c = ControlMsg::default();
            c.h.seq = k;
            c.u = Values::from_slice(&[k as f64 * 0.1, -1e-300]).unwrap();
            c.gain_version = k / 300;
            w.push(1_000 + k, &c);
            sent.push((1_000 + k, c));
        }
        w.flush();
        assert_eq!((w.records, w.error.as_deref()), (1000, None));
        let r = read::<ControlMsg>(&path).unwrap();
        assert_eq!(r.header, header);
        assert_eq!(r.samples, sent);
        assert_eq!(r.truncated_bytes, 0);

        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .unwrap();
        f.write_all(&[1, 2, 3]).unwrap();
        let r = read::<ControlMsg>(&path).unwrap();
        assert_eq!((r.samples.len(), r.truncated_bytes), (1000, 3));
    }

    #[test]
    fn a_file_of_another_type_or_garbage_is_refused_naming_the_file() {
        let path = tmp("types");
        let mut w = Writer::<StateMsg>::create(&path, &FileHeader::of::<StateMsg>(1, 1));
        w.push(0, &StateMsg::default());
        w.flush();
        let e = read::<ControlMsg>(&path).unwrap_err().to_string();
        assert!(
            e.contains("control.bin") && e.contains("obsloop::v3::StateMsg"),
            "{e}"
        );
        std::fs::write(&path, b"not a record").unwrap();
        let e = read::<ControlMsg>(&path).unwrap_err();
        assert_eq!(e.exit_code(), 2);
        assert!(e.to_string().contains("bad magic"), "{e}");
    }

    #[test]
    fn a_full_disk_stops_the_writer_without_panicking() {
        let Ok(full) = File::options().write(true).open("/dev/full") else {
            return; // no /dev/full on this host
        };
        let path = Path::new("/dev/full");
        let mut w = Writer::<ControlMsg>::on_file(full, path, &FileHeader::of::<ControlMsg>(0, 1));
        for k in 0..10_000 {
            w.push(k, &ControlMsg::default());
        }
        w.flush();
        let e = w.error.clone().expect("a write to /dev/full fails");
        assert!(e.contains("/dev/full"), "{e}");
        assert_eq!(w.records + w.dropped, 10_000);
        assert!(w.dropped > 0);
        assert_eq!(w.written, 0);
    }

    fn control(seq: u64) -> ControlMsg {
        let mut c = ControlMsg::default();
        c.h.seq = seq;
        c
    }

    /// A fresh file at `tmp(name)` with `seqs`, flushed and (if `close`) closed.
    fn written(name: &str, seqs: std::ops::Range<u64>, close: bool) -> PathBuf {
        let path = tmp(name);
        let _ = std::fs::remove_file(&path);
        let mut w = Writer::<ControlMsg>::create(&path, &FileHeader::of::<ControlMsg>(3, 1));
        for k in seqs {
            w.push(k, &control(k));
        }
        if close {
            w.close();
        } else {
            w.flush();
        }
        path
    }

    fn not_whole(path: &Path) -> Option<String> {
        read::<ControlMsg>(path).unwrap().not_whole()
    }

    #[test]
    fn a_closed_file_is_whole_and_a_cut_or_duplicated_record_is_named_by_tick() {
        let path = written("whole", 0..10, true);
        let r = read::<ControlMsg>(&path).unwrap();
        assert_eq!(
            (r.header.closed, r.header.records, r.header.unwritten),
            (1, 10, 0)
        );
        assert_eq!(r.not_whole(), None);
        let record = 8 + size_of::<ControlMsg>();
        let bytes = std::fs::read(&path).unwrap();

        std::fs::write(&path, &bytes[..bytes.len() - record]).unwrap();
        let e = not_whole(&path).expect("a cut file is not whole");
        assert!(
            e.contains("cut: 9 of the 10") && e.contains("tick 8"),
            "{e}"
        );

        let fifth = &bytes[HEADER_LEN + 5 * record..HEADER_LEN + 6 * record];
        let dup = [
            &bytes[..HEADER_LEN + 6 * record],
            fifth,
            &bytes[HEADER_LEN + 6 * record..],
        ];
        std::fs::write(&path, dup.concat()).unwrap();
        let e = not_whole(&path).expect("a duplicated record is refused");
        assert!(e.contains("tick 5 is recorded twice"), "{e}");

        std::fs::write(&path, [&bytes[..], &[0u8; 5]].concat()).unwrap();
        let e = not_whole(&path).expect("a partial tail is refused");
        assert!(
            e.contains("5 bytes of a partial record") && e.contains("tick 9"),
            "{e}"
        );

        let open = written("open", 0..4, false);
        let e = not_whole(&open).expect("a file never closed");
        assert!(e.contains("never closed") && e.contains("tick 3"), "{e}");
    }

    #[test]
    fn a_second_writer_appends_after_a_gap_marker_and_never_truncates() {
        // The first instance is killed: flushed, never closed, a partial record at the end.
        let path = written("append", 0..5, false);
        let mut f = File::options().append(true).open(&path).unwrap();
        f.write_all(&[7; 11]).unwrap();
        let mut w = Writer::<ControlMsg>::create(&path, &FileHeader::of::<ControlMsg>(3, 1));
        assert_eq!((w.records, w.written), (5, 5));
        for k in 8..12 {
            w.push(k, &control(k));
        }
        w.close();
        assert_eq!(w.error, None);
        let r = read::<ControlMsg>(&path).unwrap();
        let seqs: Vec<u64> = r.samples.iter().map(|(_, c)| c.h.seq).collect();
        assert_eq!(seqs, [0, 1, 2, 3, 4, 8, 9, 10, 11]);
        assert_eq!((r.gaps.clone(), r.truncated_bytes), (vec![5], 0));
        assert_eq!(
            (r.header.closed, r.header.gaps, r.header.records),
            (1, 1, 9)
        );
        let e = r.not_whole().expect("a gap is not whole");
        assert!(e.contains("between tick 4 and tick 8"), "{e}");

        // Another stream at the same path is not appended to.
        let mut w = Writer::<ControlMsg>::create(&path, &FileHeader::of::<ControlMsg>(4, 1));
        w.close();
        assert_eq!(read::<ControlMsg>(&path).unwrap().samples.len(), 0);
    }

    #[test]
    fn export_columns_match_cells() {
        let d = Dims { n: 2, p: 2, m: 1 };
        let e = EstimateMsg {
            x_hat: Values::from_slice(&[1.0, 2.0]).unwrap(),
            sigma: Values::from_slice(&[0.5, 0.25]).unwrap(),
            ..EstimateMsg::default()
        };
        let mut cells = Vec::new();
        e.cells(d, &mut cells);
        let cols = EstimateMsg::columns(d);
        assert_eq!(cols.len(), cells.len());
        assert_eq!(
            cols[7..],
            [
                "xhat0",
                "xhat1",
                "sigma0",
                "sigma1",
                "obs_lambda_min",
                "obs_lambda_min_rel",
                "obs_cond"
            ]
        );
        assert_eq!(
            cells[7..],
            ["1.0", "2.0", "0.5", "0.25", "0.0", "0.0", "0.0"]
        );
        for (cols, cells) in [
            (GainsMsg::columns(d), {
                let mut c = Vec::new();
                GainsMsg::default().cells(d, &mut c);
                c
            }),
            (ControlMsg::columns(d), {
                let mut c = Vec::new();
                ControlMsg::default().cells(d, &mut c);
                c
            }),
        ] {
            assert_eq!(cols.len(), cells.len(), "{cols:?}");
        }
    }
}

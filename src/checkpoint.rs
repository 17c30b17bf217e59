//! Checkpoint files: an atomic writer and a small versioned container for the training state
//! that is not burn's (the world model, imagination's RNGs, the replay buffers). burn saves the
//! networks and optimisers itself (`agent::nets`, `agent::cacla`, `train`).
//!
//! # Atomic writes
//!
//! [`write_atomic`] (and its streaming form [`write_atomic_with`]) writes `PATH.tmp` in the same
//! directory, fsyncs it, renames it over `PATH` and fsyncs the directory. A crash or an error at
//! any point leaves the previous `PATH` as it was (an error also removes the temp file).
//!
//! # Container format, version [`FORMAT_VERSION`]
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 8 | magic `LGRSPCKP` ([`MAGIC`]) |
//! | 8 | 4 | format version, u32 little-endian |
//! | 12 | 16 | kind: what the file holds (e.g. `world-model`), ASCII, zero-padded |
//! | 28 | 8 | payload length in bytes, u64 little-endian |
//! | 36 | 4 | CRC-32 (IEEE) of the payload, u32 little-endian |
//! | 40 | payload length | the value, bincode 1 (fixed-width little-endian integers) |
//!
//! The payload is the value's serde encoding under bincode 1 with fixed-width integers: every
//! f32/f64 is its 4/8 little-endian bytes (bit-exact, NaN payloads included), a `Vec` is a u64
//! length then its elements, u8 frames (`serde_bytes`) are raw bytes. Derived caches (the ITM's
//! search blocks, the sum tree's inner nodes, dirty flags) are not stored: each type rebuilds
//! them, and checks its invariants, when it is deserialised, so a file that decodes also gives
//! a consistent value.
//!
//! Loading checks, in order: the header is complete, the magic, the version, the kind, that the
//! file is exactly header + payload long (truncation), the CRC over the payload (corruption,
//! checked in a pass of its own before anything is decoded, so a damaged length prefix cannot
//! make the decoder allocate wildly), then decodes with a byte limit of the payload length and
//! checks that it used the whole payload. Every error names the file.
//!
//! A type opts in with [`Checkpoint`] (a `KIND` string plus serde); a caller that wants several
//! pieces in one file can put them in one struct of its own and implement [`Checkpoint`] for it.

use std::fs::{self, File, OpenOptions};
use std::io::{self, BufReader, BufWriter, Cursor, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context, Result};
use bincode::Options;
use serde::de::DeserializeOwned;
use serde::Serialize;

/// The first 8 bytes of every checkpoint.
pub const MAGIC: [u8; 8] = *b"LGRSPCKP";
/// The container and payload layout this build writes and reads. Version 2: the learner's
/// config gained `actor_out_init` and `rec_reduction`, and the trainer's loss sums their window
/// (files of version 1 are refused by name, not misread). Version 3: the trainer's state split
/// its RNG into an action stream and a replay stream, and its config gained the greedy
/// evaluation's fields. Version 4: the trainer's config gained `latent_bias_init`. Version 5: it
/// gained `imagination_starts`. Version 6: the world model gained φ's running scale
/// (`e_max_units`). Version 7: the trainer's per-episode totals gained the rollout counts of
/// `metrics.csv` (`rollouts`, `capped_rollouts`). Version 8: the trainer's config gained
/// `target_updates` and `beta_anneal_episodes`, the world model's `model_steps`, the loss window
/// the target-update and model-step counts, imagination its rejected-rollout count. A kind
/// whose payload did not change may still read older files ([`load_since`]). Version 9
/// (2026-12-21): the trainer's config gained `observation`, `state_time`, `time_limit` and
/// `intrinsic_minmax`, its state the real-transition buffer of `observation = "state"`, and
/// r_int's baseline its running range. Version 10 (2026-12-24): the trainer's config gained
/// `imagined_time_limit`, the world model's config and imagination `imagined_support`.
pub const FORMAT_VERSION: u32 = 10;
/// Bytes of the header before the payload.
pub const HEADER_LEN: usize = 40;
/// Longest kind string.
pub const KIND_LEN: usize = 16;

/// A value that can be saved as one checkpoint file.
pub trait Checkpoint: Serialize + DeserializeOwned {
    /// What the file holds (at most [`KIND_LEN`] ASCII bytes), checked on load.
    const KIND: &'static str;

    /// Writes `self` to `path` atomically (see the module doc).
    fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        save(path.as_ref(), Self::KIND, self)
    }

    /// Reads a value saved by [`Checkpoint::save`]; the error names the file.
    fn load(path: impl AsRef<Path>) -> Result<Self> {
        load(path.as_ref(), Self::KIND)
    }

    /// The file's bytes, in memory.
    fn to_bytes(&self) -> Result<Vec<u8>> {
        to_bytes(Self::KIND, self)
    }

    /// The value from [`Checkpoint::to_bytes`]'s bytes.
    fn from_bytes(bytes: &[u8]) -> Result<Self> {
        from_bytes(Self::KIND, bytes)
    }
}

/// `path` with `.<pid>.tmp` appended to its file name (same directory, so the rename is atomic;
/// the process id, so that two processes writing one file, as two `reproduce` calls on one
/// folder write its `preset.toml`, do not write into each other's temp file).
pub fn temp_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(format!(".{}.tmp", std::process::id()));
    path.with_file_name(name)
}

/// Writes `bytes` to `path` atomically: `path.tmp`, fsync, rename, fsync of the directory.
pub fn write_atomic(path: impl AsRef<Path>, bytes: &[u8]) -> Result<()> {
    write_atomic_with(path, |w| Ok(w.write_all(bytes)?))
}

/// Writes `bytes` to `path` only if no file is there, atomically and with one winner among
/// processes racing to create it: a uniquely named temp file, fsync, then a hard link to
/// `path`, which fails if `path` exists. Returns whether this call wrote it.
pub fn write_new(path: impl AsRef<Path>, bytes: &[u8]) -> Result<bool> {
    let path = path.as_ref();
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(format!(".{}.new", std::process::id()));
    let tmp = path.with_file_name(name);
    let res = (|| -> Result<bool> {
        let mut f = File::create(&tmp)
            .with_context(|| format!("cannot create the temp file {}", tmp.display()))?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        match fs::hard_link(&tmp, path) {
            Ok(()) => {
                sync_dir(path);
                Ok(true)
            }
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => Ok(false),
            Err(e) => Err(e).with_context(|| format!("cannot create {}", path.display())),
        }
    })();
    let _ = fs::remove_file(&tmp);
    res.with_context(|| format!("writing {}", path.display()))
}

/// Removes the file at `path` if there is one.
pub fn remove_if_exists(path: impl AsRef<Path>) -> Result<()> {
    let path = path.as_ref();
    match fs::remove_file(path) {
        Err(e) if e.kind() != io::ErrorKind::NotFound => {
            Err(e).with_context(|| format!("cannot remove {}", path.display()))
        }
        _ => Ok(()),
    }
}

/// [`write_atomic`] with the content streamed by `write` (buffered) into the temp file. If
/// `write` or any later step fails, the temp file is removed and `path` is left as it was.
pub fn write_atomic_with(
    path: impl AsRef<Path>,
    write: impl FnOnce(&mut BufWriter<File>) -> Result<()>,
) -> Result<()> {
    let path = path.as_ref();
    let tmp = temp_path(path);
    let res = (|| -> Result<()> {
        let file = File::create(&tmp)
            .with_context(|| format!("cannot create the temp file {}", tmp.display()))?;
        let mut w = BufWriter::with_capacity(1 << 20, file);
        write(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        drop(file);
        fs::rename(&tmp, path)
            .with_context(|| format!("cannot rename {} to {}", tmp.display(), path.display()))?;
        sync_dir(path);
        Ok(())
    })();
    if res.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    res.with_context(|| format!("writing checkpoint {}", path.display()))
}

/// fsync of the directory holding `path`, so the rename itself is durable (best effort: not
/// every platform can open a directory).
fn sync_dir(path: &Path) {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
}

/// The bincode settings of the payload (both directions; unchanged since version 1).
fn options() -> impl Options {
    bincode::DefaultOptions::new()
        .with_fixint_encoding()
        .with_little_endian()
}

/// Counts and checksums what passes through to `inner`.
struct CrcWriter<W> {
    inner: W,
    crc: crc32fast::Hasher,
    len: u64,
}

impl<W: Write> Write for CrcWriter<W> {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.crc.update(&buf[..n]);
        self.len += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

fn kind_bytes(kind: &str) -> Result<[u8; KIND_LEN]> {
    ensure!(
        kind.is_ascii() && !kind.is_empty() && kind.len() <= KIND_LEN && !kind.contains('\0'),
        "checkpoint kind {kind:?} must be 1 to {KIND_LEN} ASCII bytes"
    );
    let mut k = [0u8; KIND_LEN];
    k[..kind.len()].copy_from_slice(kind.as_bytes());
    Ok(k)
}

/// Writes header + payload of `value` to `w` (a seekable writer positioned at its start).
fn encode<W: Write + Seek, T: Serialize + ?Sized>(w: &mut W, kind: &str, value: &T) -> Result<()> {
    let kind = kind_bytes(kind)?;
    w.write_all(&[0u8; HEADER_LEN])?;
    let mut cw = CrcWriter {
        inner: &mut *w,
        crc: crc32fast::Hasher::new(),
        len: 0,
    };
    options()
        .serialize_into(&mut cw, value)
        .context("encoding the checkpoint")?;
    let (len, crc) = (cw.len, cw.crc.finalize());
    let mut h = [0u8; HEADER_LEN];
    h[0..8].copy_from_slice(&MAGIC);
    h[8..12].copy_from_slice(&FORMAT_VERSION.to_le_bytes());
    h[12..28].copy_from_slice(&kind);
    h[28..36].copy_from_slice(&len.to_le_bytes());
    h[36..40].copy_from_slice(&crc.to_le_bytes());
    w.seek(SeekFrom::Start(0))?;
    w.write_all(&h)?;
    w.seek(SeekFrom::End(0))?;
    w.flush()?;
    Ok(())
}

/// Checks the header and CRC of a container of `total` bytes in `r`, then decodes its payload.
/// Accepts format versions `oldest..=FORMAT_VERSION`.
fn decode<R: Read + Seek, T: DeserializeOwned>(
    r: &mut R,
    total: u64,
    kind: &str,
    oldest: u32,
) -> Result<T> {
    let want = kind_bytes(kind)?;
    ensure!(
        total >= HEADER_LEN as u64,
        "truncated: {total} bytes, shorter than the {HEADER_LEN}-byte header"
    );
    let mut h = [0u8; HEADER_LEN];
    r.read_exact(&mut h)?;
    ensure!(
        h[0..8] == MAGIC,
        "not a lagrasp checkpoint (the magic is {:?}, expected {:?})",
        String::from_utf8_lossy(&h[0..8]),
        String::from_utf8_lossy(&MAGIC)
    );
    let version = u32::from_le_bytes(h[8..12].try_into()?);
    let reads = if oldest == FORMAT_VERSION {
        format!("version {FORMAT_VERSION}")
    } else {
        format!("versions {oldest}-{FORMAT_VERSION}")
    };
    ensure!(
        (oldest..=FORMAT_VERSION).contains(&version),
        "checkpoint format version {version}; this build reads {reads} of a `{kind}` file \
         (written by another lagrasp build: retrain, or load it with the build that wrote it)"
    );
    if h[12..28] != want {
        let got = String::from_utf8_lossy(&h[12..28]);
        bail!(
            "holds a `{}` checkpoint, expected `{kind}`",
            got.trim_end_matches('\0')
        );
    }
    let len = u64::from_le_bytes(h[28..36].try_into()?);
    let crc = u32::from_le_bytes(h[36..40].try_into()?);
    let have = total - HEADER_LEN as u64;
    ensure!(
        len == have,
        "truncated or corrupt: the header says {len} payload bytes, the file has {have}"
    );
    // Pass 1: the CRC, before anything is decoded.
    let mut hasher = crc32fast::Hasher::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut left = len;
    while left > 0 {
        let n = left.min(buf.len() as u64) as usize;
        r.read_exact(&mut buf[..n])?;
        hasher.update(&buf[..n]);
        left -= n as u64;
    }
    let got = hasher.finalize();
    ensure!(
        got == crc,
        "corrupt: the payload's CRC-32 is {got:#010x}, the header says {crc:#010x}"
    );
    // Pass 2: decode, within the payload's length.
    r.seek(SeekFrom::Start(HEADER_LEN as u64))?;
    let mut limited = BufReader::with_capacity(1 << 20, r.take(len));
    let value: T = options()
        .with_limit(len)
        .deserialize_from(&mut limited)
        .context("decoding the checkpoint")?;
    let rest = io::copy(&mut limited, &mut io::sink())?;
    ensure!(
        rest == 0,
        "corrupt: {rest} payload bytes left over after decoding"
    );
    Ok(value)
}

/// Saves `value` as a checkpoint of `kind` to `path`, atomically.
pub fn save<T: Serialize + ?Sized>(path: &Path, kind: &str, value: &T) -> Result<()> {
    // The payload streams through the temp file's buffer; the header goes in last, at offset 0
    // (BufWriter flushes before it seeks).
    write_atomic_with(path, |w| encode(w, kind, value))
}

/// Loads a checkpoint of `kind` from `path`; every error names the file.
pub fn load<T: DeserializeOwned>(path: &Path, kind: &str) -> Result<T> {
    load_since(path, kind, FORMAT_VERSION)
}

/// [`load`] for a kind whose payload has not changed since format version `oldest`: it also
/// reads files of versions `oldest..FORMAT_VERSION`.
pub fn load_since<T: DeserializeOwned>(path: &Path, kind: &str, oldest: u32) -> Result<T> {
    let res = (|| -> Result<T> {
        let mut f = OpenOptions::new().read(true).open(path)?;
        let total = f.metadata()?.len();
        decode(&mut f, total, kind, oldest)
    })();
    res.with_context(|| format!("cannot load checkpoint {}", path.display()))
}

/// The bytes of a checkpoint file of `kind` holding `value`.
pub fn to_bytes<T: Serialize + ?Sized>(kind: &str, value: &T) -> Result<Vec<u8>> {
    let mut c = Cursor::new(Vec::new());
    encode(&mut c, kind, value)?;
    Ok(c.into_inner())
}

/// The value of a checkpoint of `kind` given as bytes.
pub fn from_bytes<T: DeserializeOwned>(kind: &str, bytes: &[u8]) -> Result<T> {
    decode(
        &mut Cursor::new(bytes),
        bytes.len() as u64,
        kind,
        FORMAT_VERSION,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::{Deserialize, Serializer};

    #[derive(Debug, Serialize, Deserialize)]
    struct Thing {
        xs: Vec<f32>,
        #[serde(with = "serde_bytes")]
        raw: Vec<u8>,
        n: u64,
    }

    impl Checkpoint for Thing {
        const KIND: &'static str = "thing";
    }

    fn thing() -> Thing {
        Thing {
            xs: vec![1.5, -0.0, f32::INFINITY, f32::from_bits(0x7fc0_1234)],
            raw: (0..=255).collect(),
            n: 42,
        }
    }

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("lagrasp-ckpt-{name}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&d);
        fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn round_trip_is_bit_exact_and_compact() {
        let t = thing();
        let bytes = t.to_bytes().unwrap();
        // Header, 3 lengths/counters, 4 floats, 256 raw bytes.
        assert_eq!(bytes.len(), HEADER_LEN + 8 + 16 + 8 + 256 + 8);
        assert_eq!(&bytes[..8], b"LGRSPCKP");
        let back = Thing::from_bytes(&bytes).unwrap();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&back.xs), bits(&t.xs));
        assert_eq!((&back.raw, back.n), (&t.raw, t.n));

        let d = dir("rt");
        let p = d.join("thing.ckpt");
        t.save(&p).unwrap();
        assert!(fs::read(&p).unwrap() == bytes);
        assert!(!temp_path(&p).exists());
        assert_eq!(bits(&Thing::load(&p).unwrap().xs), bits(&t.xs));
    }

    #[test]
    fn missing_truncated_corrupt_and_foreign_files_are_named_errors() {
        let d = dir("bad");
        let p = d.join("thing.ckpt");
        let err = |p: &Path| format!("{:#}", Thing::load(p).unwrap_err());

        let e = err(&p);
        assert!(e.contains(&p.display().to_string()), "{e}");

        let good = thing().to_bytes().unwrap();
        let newer = format!(
            "format version {}; this build reads version {FORMAT_VERSION}",
            FORMAT_VERSION + 1
        );
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (good[..20].to_vec(), "shorter than the 40-byte header"),
            (good[..good.len() - 1].to_vec(), "truncated or corrupt"),
            ([good.clone(), vec![0]].concat(), "truncated or corrupt"),
            (
                {
                    let mut b = good.clone();
                    b[HEADER_LEN + 30] ^= 0x10;
                    b
                },
                "CRC-32",
            ),
            (
                {
                    let mut b = good.clone();
                    b[0] = b'X';
                    b
                },
                "not a lagrasp checkpoint",
            ),
            (
                {
                    let mut b = good.clone();
                    b[8..12].copy_from_slice(&(FORMAT_VERSION + 1).to_le_bytes());
                    b
                },
                newer.as_str(),
            ),
        ];
        for (bytes, want) in cases {
            fs::write(&p, &bytes).unwrap();
            let e = err(&p);
            assert!(
                e.contains(want) && e.contains(&p.display().to_string()),
                "want {want:?}: {e}"
            );
        }
        fs::write(&p, to_bytes("other-kind", &thing()).unwrap()).unwrap();
        let e = err(&p);
        assert!(e.contains("`other-kind`") && e.contains("`thing`"), "{e}");
    }

    /// `load_since` reads the versions from `oldest` on, and `load` only this build's.
    #[test]
    fn load_since_reads_older_versions_of_an_unchanged_kind() {
        let d = dir("since");
        let p = d.join("thing.ckpt");
        let with_version = |v: u32| {
            let mut b = thing().to_bytes().unwrap();
            b[8..12].copy_from_slice(&v.to_le_bytes());
            fs::write(&p, &b).unwrap();
        };
        with_version(FORMAT_VERSION - 1);
        let back: Thing = load_since(&p, Thing::KIND, FORMAT_VERSION - 1).unwrap();
        assert_eq!((back.raw, back.n), (thing().raw, thing().n));
        let e = format!("{:#}", load::<Thing>(&p, Thing::KIND).unwrap_err());
        let want = format!("this build reads version {FORMAT_VERSION} of a `thing` file");
        assert!(e.contains(&want), "{e}");
        with_version(FORMAT_VERSION - 2);
        let e = format!(
            "{:#}",
            load_since::<Thing>(&p, Thing::KIND, FORMAT_VERSION - 1).unwrap_err()
        );
        let want = format!("reads versions {}-{FORMAT_VERSION}", FORMAT_VERSION - 1);
        assert!(e.contains(&want), "{e}");
    }

    /// Serialises half-way, then fails.
    struct Failing;

    impl Serialize for Failing {
        fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
            use serde::ser::{Error, SerializeSeq};
            let mut seq = s.serialize_seq(Some(1 << 20))?;
            for i in 0..100_000u32 {
                seq.serialize_element(&i)?;
            }
            Err(S::Error::custom("disk full (simulated)"))
        }
    }

    #[test]
    fn remove_if_exists_removes_a_file_and_accepts_none() {
        let d = dir("remove");
        let p = d.join("f.csv");
        fs::write(&p, b"x").unwrap();
        remove_if_exists(&p).unwrap();
        assert!(!p.exists());
        remove_if_exists(&p).unwrap();
        assert!(remove_if_exists(&d).is_err(), "a directory is not a file");
    }

    #[test]
    fn a_failed_write_leaves_the_previous_checkpoint_intact() {
        let d = dir("fail");
        let p = d.join("thing.ckpt");
        thing().save(&p).unwrap();
        let before = fs::read(&p).unwrap();
        let e = format!("{:#}", save(&p, "thing", &Failing).unwrap_err());
        assert!(
            e.contains("simulated") && e.contains(&p.display().to_string()),
            "{e}"
        );
        assert!(fs::read(&p).unwrap() == before, "the old file is intact");
        assert!(!temp_path(&p).exists(), "the temp file is removed");
        assert!(Thing::load(&p).unwrap().to_bytes().unwrap() == before);
        // A write into a missing directory fails and names the file.
        let q = d.join("missing").join("x.ckpt");
        let e = format!("{:#}", write_atomic(&q, b"abc").unwrap_err());
        assert!(e.contains(&q.display().to_string()), "{e}");
        write_atomic(&p, b"replaced").unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"replaced");
    }
}

//! TensorBoard event files of a run, in `DIR/tb/` (`tensorboard --logdir runs/`).
//!
//! The files are a view of the run's CSVs, not a second log: every event is made from a line of
//! `metrics.csv`, `losses.csv` or `eval.csv` by the functions below, both while the run writes
//! those lines ([`crate::run_dir::RunFiles`]) and when [`rebuild`] writes the file again from the
//! CSVs (at every start and resume of a run, and by `lagrasp report --tensorboard` for runs of
//! older versions). So the events equal the CSVs by construction, and a resumed run has no
//! duplicate steps: its resume trims the CSVs to the checkpoint and rebuilds the event file from
//! them, replacing the file the killed process wrote (whose events past the checkpoint are thus
//! gone; until the resume, TensorBoard shows them).
//!
//! Format: a file `events.out.tfevents.<unix secs>.<host>` of TFRecord frames (`u64` length LE,
//! `u32` masked CRC-32C of those 8 bytes, the bytes, `u32` masked CRC-32C of the bytes), each an
//! `Event` protobuf (tensorflow/core/util/event.proto): the first has `file_version =
//! "brain.Event:2"`, the others one `Summary.Value` with a `simple_value`.
//!
//! Tags and steps. The step of every event is an environment-step count (TensorBoard keeps one
//! value per step and tag: a record preempts those of its tag at the same or a later step, so
//! the steps of a tag rise strictly):
//! - `episode/<column>` (one per episode, the `metrics.csv` columns but `episode`, `env` and
//!   `wall_s`): at the index of the env step that ended it, counting the N environments of a
//!   lockstep in order (the lockstep that took the count from S to S + N ended env i's episode
//!   at S + i + 1);
//! - `train/<column>` (the `losses.csv` columns but `env_steps`): at the lockstep's count;
//! - `eval/<column>` (the `eval.csv` columns but `env_steps`): at its `env_steps`.
//!
//! Wall times: the run's origin plus the training seconds (`wall_s`) of the lockstep's episodes,
//! so TensorBoard's "relative" axis counts training time over every process of a resumed run.

use anyhow::{bail, Context, Result};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// The header of a run's `eval.csv` when it has none (runs of versions before greedy
/// evaluations): no rows.
const NO_EVAL: &str = "episodes,env_steps";

/// The folder of a run directory that holds its event file.
pub const TB_DIR: &str = "tb";

/// The prefix of an event file's name (TensorBoard reads the files whose name contains
/// `tfevents`).
pub const FILE_PREFIX: &str = "events.out.tfevents.";

/// The `file_version` of the first event of a file.
pub const FILE_VERSION: &str = "brain.Event:2";

/// The protobuf messages of tensorflow/core/util/event.proto and summary.proto that scalars need
/// (field numbers as there).
pub mod proto {
    /// `Event`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Event {
        #[prost(double, tag = "1")]
        pub wall_time: f64,
        #[prost(int64, tag = "2")]
        pub step: i64,
        #[prost(oneof = "What", tags = "3, 5")]
        pub what: Option<What>,
    }

    /// `Event.what`.
    #[derive(Clone, PartialEq, prost::Oneof)]
    pub enum What {
        #[prost(string, tag = "3")]
        FileVersion(String),
        #[prost(message, tag = "5")]
        Summary(Summary),
    }

    /// `Summary`.
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Summary {
        #[prost(message, repeated, tag = "1")]
        pub value: Vec<Value>,
    }

    /// `Summary.Value`. Its value is a oneof, so a `simple_value` of 0 is written (a plain proto3
    /// float of 0 would be left out, and TensorBoard would drop the point).
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Value {
        #[prost(string, tag = "1")]
        pub tag: String,
        #[prost(oneof = "Kind", tags = "2")]
        pub kind: Option<Kind>,
    }

    /// `Summary.Value.value`.
    #[derive(Clone, PartialEq, prost::Oneof)]
    pub enum Kind {
        #[prost(float, tag = "2")]
        SimpleValue(f32),
    }
}

/// TFRecord's masked CRC-32C: `((crc >> 15) | (crc << 17)) + 0xa282ead8`.
pub fn masked_crc32c(bytes: &[u8]) -> u32 {
    let crc = crc32c::crc32c(bytes);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// Appends `payload` as one TFRecord frame to `out`.
pub fn frame(payload: &[u8], out: &mut Vec<u8>) {
    let len = (payload.len() as u64).to_le_bytes();
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    out.extend_from_slice(payload);
    out.extend_from_slice(&masked_crc32c(payload).to_le_bytes());
}

/// One scalar event.
#[derive(Clone, Debug, PartialEq)]
pub struct Scalar {
    pub tag: String,
    pub step: i64,
    pub value: f32,
    pub wall_time: f64,
}

impl Scalar {
    /// The TFRecord frame of this scalar's `Event`.
    fn encode(&self, out: &mut Vec<u8>) {
        let event = proto::Event {
            wall_time: self.wall_time,
            step: self.step,
            what: Some(proto::What::Summary(proto::Summary {
                value: vec![proto::Value {
                    tag: self.tag.clone(),
                    kind: Some(proto::Kind::SimpleValue(self.value)),
                }],
            })),
        };
        frame(&prost::Message::encode_to_vec(&event), out);
    }
}

/// The column names of a CSV header and the positions of the ones a view takes.
struct Columns {
    names: Vec<String>,
}

impl Columns {
    fn new(header: &str) -> Self {
        Self {
            names: header.split(',').map(str::to_string).collect(),
        }
    }

    fn index(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }
}

/// The `metrics.csv` columns that are not episode events.
const EPISODE_SKIP: [&str; 3] = ["episode", "env", "wall_s"];

/// A field of `line` (of the file `what`), parsed.
fn field<T: std::str::FromStr>(fields: &[&str], i: usize, what: &str, name: &str) -> Result<T> {
    fields
        .get(i)
        .and_then(|v| v.parse().ok())
        .with_context(|| format!("{what}: the field `{name}` is missing or not a number"))
}

/// The scalars of one CSV line under `prefix/`: every column but `skip` whose field is not
/// empty, at `step`.
fn line_scalars(
    cols: &Columns,
    line: &str,
    prefix: &str,
    skip: &[&str],
    step: i64,
    wall_time: f64,
    what: &str,
) -> Result<Vec<Scalar>> {
    let fields: Vec<&str> = line.split(',').collect();
    let mut out = Vec::new();
    for (i, name) in cols.names.iter().enumerate() {
        // An empty field is a mean over nothing (a loss before the first update): no point.
        if skip.contains(&name.as_str()) || fields.get(i).is_some_and(|f| f.is_empty()) {
            continue;
        }
        out.push(Scalar {
            tag: format!("{prefix}/{name}"),
            step,
            value: field(&fields, i, what, name)?,
            wall_time,
        });
    }
    Ok(out)
}

/// Makes the events of a run's lines, lockstep by lockstep, in the order the run wrote them.
pub struct View {
    /// N, the environments of a lockstep.
    envs: usize,
    /// Unix seconds at which the run's training time `wall_s` was 0.
    origin: f64,
    metrics: Columns,
    losses: Columns,
    eval: Columns,
    /// The training seconds of the latest lockstep that ended a logged episode.
    wall_s: f64,
}

impl View {
    /// A view of a run of `envs` environments whose CSVs have these headers.
    pub fn new(envs: usize, origin: f64, metrics: &str, losses: &str, eval: &str) -> Result<Self> {
        anyhow::ensure!(envs > 0, "a run has at least one environment");
        let view = Self {
            envs,
            origin,
            metrics: Columns::new(metrics),
            losses: Columns::new(losses),
            eval: Columns::new(eval),
            wall_s: 0.0,
        };
        for (cols, name, file) in [
            (&view.metrics, "env", "metrics.csv"),
            (&view.metrics, "wall_s", "metrics.csv"),
            (&view.losses, "env_steps", "losses.csv"),
            (&view.eval, "env_steps", "eval.csv"),
        ] {
            anyhow::ensure!(cols.index(name).is_some(), "{file} has no `{name}` column");
        }
        Ok(view)
    }

    /// The events of one lockstep: the `metrics.csv` lines of the episodes it ended and its
    /// `losses.csv` line (whose `env_steps` is the count after it), in step order per tag.
    pub fn lockstep(&mut self, episodes: &[&str], losses: &str) -> Result<Vec<Scalar>> {
        let lf: Vec<&str> = losses.split(',').collect();
        let env_steps: i64 = field(
            &lf,
            self.losses.index("env_steps").unwrap_or(0),
            "losses.csv",
            "env_steps",
        )?;
        let (env_i, wall_i) = (
            self.metrics.index("env").unwrap_or(0),
            self.metrics.index("wall_s").unwrap_or(0),
        );
        let mut ended: Vec<(i64, f64, &str)> = Vec::with_capacity(episodes.len());
        for line in episodes {
            let f: Vec<&str> = line.split(',').collect();
            let env: usize = field(&f, env_i, "metrics.csv", "env")?;
            if env >= self.envs {
                bail!(
                    "metrics.csv: env {env} in a run of {} environments",
                    self.envs
                );
            }
            let wall: f64 = field(&f, wall_i, "metrics.csv", "wall_s")?;
            let step = env_steps - self.envs as i64 + env as i64 + 1;
            ended.push((step, wall, line));
        }
        ended.sort_by_key(|e| e.0);
        let mut out = Vec::new();
        for (step, wall, line) in ended {
            self.wall_s = self.wall_s.max(wall);
            out.extend(line_scalars(
                &self.metrics,
                line,
                "episode",
                &EPISODE_SKIP,
                step,
                self.origin + wall,
                "metrics.csv",
            )?);
        }
        out.extend(line_scalars(
            &self.losses,
            losses,
            "train",
            &["env_steps"],
            env_steps,
            self.origin + self.wall_s,
            "losses.csv",
        )?);
        Ok(out)
    }

    /// The events of one `eval.csv` line.
    pub fn eval(&self, line: &str) -> Result<Vec<Scalar>> {
        let f: Vec<&str> = line.split(',').collect();
        let step: i64 = field(
            &f,
            self.eval.index("env_steps").unwrap_or(0),
            "eval.csv",
            "env_steps",
        )?;
        line_scalars(
            &self.eval,
            line,
            "eval",
            &["env_steps"],
            step,
            self.origin + self.wall_s,
            "eval.csv",
        )
    }
}

/// An event file being appended to.
pub struct EventWriter {
    path: PathBuf,
    file: BufWriter<File>,
    buf: Vec<u8>,
}

impl EventWriter {
    /// Appends `scalars`.
    pub fn write(&mut self, scalars: &[Scalar]) -> Result<()> {
        self.buf.clear();
        for s in scalars {
            s.encode(&mut self.buf);
        }
        self.file
            .write_all(&self.buf)
            .with_context(|| format!("cannot write {}", self.path.display()))
    }

    pub fn flush(&mut self) -> Result<()> {
        self.file
            .flush()
            .with_context(|| format!("cannot write {}", self.path.display()))
    }

    /// [`EventWriter::flush`], then fsync.
    pub fn sync(&mut self) -> Result<()> {
        self.flush()?;
        self.file
            .get_ref()
            .sync_data()
            .with_context(|| format!("cannot sync {}", self.path.display()))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// The host name for the file name (`localhost` when unknown).
fn host() -> String {
    let name = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_default();
    let name: String = name
        .trim()
        .chars()
        .filter(|c| c.is_ascii_alphanumeric() || "-_.".contains(*c))
        .collect();
    if name.is_empty() {
        "localhost".into()
    } else {
        name
    }
}

/// Unix seconds now.
pub fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Reads `dir/name` (a CSV of the run).
fn read_csv(dir: &Path, name: &str) -> Result<String> {
    let p = dir.join(name);
    std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))
}

/// All the events of the run in `dir` (of `envs` environments), made from its CSVs as the run
/// made them while it wrote them: lockstep by lockstep (a lockstep is a `losses.csv` row; its
/// episodes the `metrics.csv` rows up to its `episodes` count), with each `eval.csv` row after
/// the lockstep of its `env_steps`; and the view, to go on with the lines the run writes next.
pub fn from_csvs(dir: &Path, envs: usize, origin: f64) -> Result<(Vec<Scalar>, View)> {
    let (metrics, losses, eval) = (
        read_csv(dir, "metrics.csv")?,
        read_csv(dir, "losses.csv")?,
        if dir.join("eval.csv").exists() {
            read_csv(dir, "eval.csv")?
        } else {
            NO_EVAL.to_string()
        },
    );
    let (mut m, mut l, mut e) = (
        metrics.lines().filter(|l| !l.is_empty()),
        losses.lines().filter(|l| !l.is_empty()),
        eval.lines().filter(|l| !l.is_empty()),
    );
    let (mh, lh, eh) = (
        m.next().unwrap_or(""),
        l.next().unwrap_or(""),
        e.next().unwrap_or(NO_EVAL),
    );
    let mut view = View::new(envs, origin, mh, lh, eh)
        .with_context(|| format!("cannot make TensorBoard events of {}", dir.display()))?;
    // The column positions of the view's headers.
    let episodes_i = view
        .losses
        .index("episodes")
        .with_context(|| format!("{}/losses.csv has no `episodes` column", dir.display()))?;
    let steps_i = view.losses.index("env_steps").unwrap_or(0);
    let (ep_i, es_i) = (view.metrics.index("episode"), view.eval.index("env_steps"));
    let mut metrics_rows = m.peekable();
    let mut eval_rows = e.peekable();
    let mut out = Vec::new();
    for (i, line) in l.enumerate() {
        let what = format!("{}/losses.csv line {}", dir.display(), i + 2);
        let f: Vec<&str> = line.split(',').collect();
        let count: u64 = field(&f, episodes_i, &what, "episodes")?;
        let env_steps: u64 = field(&f, steps_i, &what, "env_steps")?;
        let mut ended = Vec::new();
        while let Some(row) = metrics_rows.peek() {
            let rf: Vec<&str> = row.split(',').collect();
            let episode: u64 = field(
                &rf,
                ep_i.unwrap_or(0),
                &format!("{}/metrics.csv", dir.display()),
                "episode",
            )?;
            if episode >= count {
                break;
            }
            ended.push(*row);
            metrics_rows.next();
        }
        out.extend(view.lockstep(&ended, line).with_context(|| what.clone())?);
        while let Some(row) = eval_rows.peek() {
            let rf: Vec<&str> = row.split(',').collect();
            let at: u64 = field(
                &rf,
                es_i.unwrap_or(0),
                &format!("{}/eval.csv", dir.display()),
                "env_steps",
            )?;
            if at > env_steps {
                break;
            }
            out.extend(view.eval(row)?);
            eval_rows.next();
        }
    }
    if let Some(row) = metrics_rows.next() {
        bail!(
            "{}/metrics.csv: the episode of `{row}` ended after the last losses.csv row",
            dir.display()
        );
    }
    Ok((out, view))
}

/// The event files in `dir/tb`.
pub fn event_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let tb = dir.join(TB_DIR);
    if !tb.exists() {
        return Ok(Vec::new());
    }
    let mut files = Vec::new();
    for entry in std::fs::read_dir(&tb).with_context(|| format!("cannot list {}", tb.display()))? {
        let entry = entry.with_context(|| format!("cannot list {}", tb.display()))?;
        if entry.file_name().to_string_lossy().starts_with(FILE_PREFIX) {
            files.push(entry.path());
        }
    }
    files.sort();
    Ok(files)
}

/// Writes the run in `dir`'s event file afresh from its CSVs ([`from_csvs`]): a new file
/// (written to a temp file and renamed) that replaces every older one in `dir/tb`, opened for
/// the run to append to, with the view that made it.
pub fn rebuild(dir: &Path, envs: usize, origin: f64) -> Result<(EventWriter, View)> {
    let (events, view) = from_csvs(dir, envs, origin)?;
    let tb = dir.join(TB_DIR);
    std::fs::create_dir_all(&tb).with_context(|| format!("cannot create {}", tb.display()))?;
    let old = event_files(dir)?;
    let name = format!("{FILE_PREFIX}{}.{}", unix_now() as u64, host());
    let path = tb.join(name);
    let mut bytes = Vec::new();
    let version = proto::Event {
        wall_time: origin,
        step: 0,
        what: Some(proto::What::FileVersion(FILE_VERSION.into())),
    };
    frame(&prost::Message::encode_to_vec(&version), &mut bytes);
    for s in &events {
        s.encode(&mut bytes);
    }
    crate::checkpoint::write_atomic(&path, &bytes)?;
    for p in old {
        if p != path {
            crate::checkpoint::remove_if_exists(&p)?;
        }
    }
    let file = std::fs::OpenOptions::new()
        .append(true)
        .open(&path)
        .with_context(|| format!("cannot open {}", path.display()))?;
    let writer = EventWriter {
        path,
        file: BufWriter::new(file),
        buf: Vec::new(),
    };
    Ok((writer, view))
}

/// For a finished run of `envs` environments in `dir` that has no event file (a run of an older
/// version): writes it from the CSVs, with the origin at `metrics.csv`'s modification time less
/// its last `wall_s`. Returns whether it wrote one.
pub fn write_if_missing(dir: &Path, envs: usize) -> Result<bool> {
    if !event_files(dir)?.is_empty() {
        return Ok(false);
    }
    let metrics = dir.join("metrics.csv");
    let text = read_csv(dir, "metrics.csv")?;
    let cols = Columns::new(text.lines().next().unwrap_or(""));
    let last_wall: f64 = match (
        cols.index("wall_s"),
        text.lines().rev().find(|l| !l.is_empty()),
    ) {
        (Some(i), Some(line)) if line != text.lines().next().unwrap_or("") => {
            let f: Vec<&str> = line.split(',').collect();
            field(&f, i, &metrics.display().to_string(), "wall_s")?
        }
        _ => 0.0,
    };
    let modified = std::fs::metadata(&metrics)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or_else(unix_now, |d| d.as_secs_f64());
    let (mut writer, _) = rebuild(dir, envs, modified - last_wall)?;
    writer.sync()?;
    Ok(true)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    // The format's mask as its documentation writes it (the code rotates).
    #[allow(clippy::manual_rotate)]
    fn masked_crc_of_known_vectors() {
        // CRC-32C check value (RFC 3720 B.4 / the Castagnoli "123456789" vector).
        assert_eq!(crc32c::crc32c(b"123456789"), 0xE306_9283);
        let crc = 0xE306_9283u32;
        assert_eq!(
            masked_crc32c(b"123456789"),
            ((crc >> 15) | (crc << 17)).wrapping_add(0xa282_ead8)
        );
    }

    #[test]
    fn a_zero_value_is_encoded() {
        let s = Scalar {
            tag: "t".into(),
            step: 3,
            value: 0.0,
            wall_time: 1.0,
        };
        let mut out = Vec::new();
        s.encode(&mut out);
        // Value { tag = 1: "t", simple_value = 2: 0f32 } = 0a 01 74 15 00 00 00 00
        let value = [0x0a, 0x01, b't', 0x15, 0, 0, 0, 0];
        assert!(out.windows(value.len()).any(|w| w == value));
    }

    #[test]
    fn episode_steps_count_the_lockstep_in_env_order() {
        let metrics = "episode,env,ext_return,int_return,success,toppled,steps,imagined,itm_nodes,wall_s,rollouts,capped_rollouts";
        let losses = "env_steps,episodes,rec_loss,critic_loss,latent_critic_loss,actor_loss,ae_updates,latent_updates,latent_live,latent_spread,latent_cv,itm_threshold,target_updates,model_steps,imagined_rejected";
        let mut v =
            View::new(4, 100.0, metrics, losses, "episodes,env_steps,success_rate").unwrap();
        let m =
            |e: usize, env: usize, wall: f64| format!("{e},{env},-10,1.5,0,1,12,3,2,{wall},1,0");
        let (a, b) = (m(0, 3, 2.0), m(1, 1, 2.0));
        let loss = "8,2,1,2,3,4,5,6,1,0.5,0.1,6,5,60,0";
        let s = v.lockstep(&[a.as_str(), b.as_str()], loss).unwrap();
        // Lockstep from 4 to 8 env steps: env 1 ended at 6, env 3 at 8.
        let ret: Vec<(i64, f32)> = s
            .iter()
            .filter(|s| s.tag == "episode/ext_return")
            .map(|s| (s.step, s.value))
            .collect();
        assert_eq!(ret, vec![(6, -10.0), (8, -10.0)]);
        let nodes: Vec<i64> = s
            .iter()
            .filter(|s| s.tag == "episode/itm_nodes")
            .map(|s| s.step)
            .collect();
        assert_eq!(nodes, vec![6, 8]);
        assert!(s
            .iter()
            .any(|s| s.tag == "train/model_steps" && s.step == 8));
        assert!(!s
            .iter()
            .any(|s| s.tag.ends_with("/env") || s.tag.ends_with("wall_s")));
        assert!(s.iter().all(|s| (s.wall_time - 102.0).abs() < 1e-9));
        // An env index past N is an error, not a step from another lockstep.
        assert!(v.lockstep(&[m(2, 4, 3.0).as_str()], loss).is_err());
    }
}

//! A run directory: the files one training run writes and reads back, and their names.
//!
//! - `config.toml` and [`SCENE_FILE`]: what the run is (written first; a resume checks its scene);
//! - `metrics.csv` ([`METRICS_HEADER`]: one [`EpisodeRow`] per episode), `losses.csv`
//!   ([`LOSSES_HEADER`]: one [`LossesRow`] per step that ended an episode), `eval.csv`
//!   ([`EVAL_HEADER`]: one row per greedy evaluation), written by [`RunFiles`] together with
//!   the TensorBoard view of those lines (`tb/`, [`crate::tensorboard`]);
//! - [`CHECKPOINT_FILE`] (everything: `crate::run_state::TrainerState`) and [`POLICY_FILE`] (the
//!   networks alone), each written to a temp file and renamed;
//! - [`BEYOND_FILE`] (rows of episodes past the target of a finished call), [`DONE_FILE`] (a
//!   finished run of `reproduce`), [`LOCK_FILE`] (held by the process that runs it).
//!
//! A checkpoint counts rows: [`RunFiles::sync`] puts them on disk before it is written, and
//! [`RunFiles::reopen`] trims a resumed run's CSVs back to them.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use crate::agent::cacla::CaclaConfig;
use crate::agent::cpu_learner::Networks;
use crate::agent::learner::{Learner, LearnerBackend};
use crate::config::TrainConfig;
use crate::gpu::ComputeDevice;

/// The checkpoint file of a run directory.
pub const CHECKPOINT_FILE: &str = "checkpoint.bin";
/// The scene a run directory's run was trained on (written when the run starts; a resume on
/// another scene is refused).
pub const SCENE_FILE: &str = "scene.toml";
/// The policy file of a run directory: the networks alone, small, for `eval` and `render`.
pub const POLICY_FILE: &str = "policy.bin";

/// The oldest checkpoint format version whose `policy.bin` layout is [`PolicyFile`]'s (versions
/// 3 and 4 changed only the trainer's state), so `eval` reads the policies of older runs.
const POLICY_SINCE_VERSION: u32 = 2;

#[derive(serde::Serialize, serde::Deserialize)]
struct PolicyFile {
    cacla: CaclaConfig,
    /// Flat networks: either learner loads them.
    networks: Networks,
}

/// Writes the networks alone to `dir`'s [`POLICY_FILE`] (temp file + rename).
pub fn save_policy(dir: &Path, cacla: &CaclaConfig, networks: Networks) -> Result<()> {
    crate::checkpoint::save(
        &dir.join(POLICY_FILE),
        "policy",
        &PolicyFile {
            cacla: cacla.clone(),
            networks,
        },
    )
}

/// The trained networks of the run in `dir` (its `policy.bin`), on `device`.
pub fn load_policy(dir: &Path, device: &ComputeDevice) -> Result<Learner> {
    let p = dir.join(POLICY_FILE);
    let f: PolicyFile = crate::checkpoint::load_since(&p, "policy", POLICY_SINCE_VERSION)?;
    let backend = LearnerBackend::for_device(device)?;
    Learner::with_networks(f.cacla, &backend, &f.networks)
        .with_context(|| format!("cannot restore the networks from {}", p.display()))
}

/// The marker a run of `reproduce` writes when it finished (its `crate::train::TrainSummary`).
pub const DONE_FILE: &str = "done.json";

/// One finished episode, as written to `metrics.csv`.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EpisodeRow {
    pub episode: usize,
    pub env: usize,
    pub ext_return: f32,
    pub int_return: f32,
    pub success: bool,
    pub toppled: bool,
    pub steps: u32,
    /// Imagined transitions made during this episode.
    pub imagined: usize,
    pub itm_nodes: usize,
    pub wall_s: f64,
    /// Imagined rollouts of at least one step that started from this episode's real steps
    /// (Algorithm 1, one per real step whose gate opened): `imagined / rollouts` is their mean
    /// depth.
    pub rollouts: usize,
    /// Of those, the rollouts that reached D_max (the rest ended at the gate, at a predicted
    /// terminal reward or at a non-finite prediction): how often the depth limit binds.
    pub capped_rollouts: usize,
}

/// The header of `metrics.csv`: one row per finished episode ([`EpisodeRow`]). `rollouts` and
/// `capped_rollouts` were added on 2026-12-13 (edad5d5), after the other columns; readers take
/// columns by name, and older runs lack those two.
pub const METRICS_HEADER: &str = "episode,env,ext_return,int_return,success,toppled,steps,imagined,itm_nodes,wall_s,rollouts,capped_rollouts";

/// One `metrics.csv` row.
pub fn metrics_line(r: &EpisodeRow) -> String {
    format!(
        "{},{},{},{},{},{},{},{},{},{:.3},{},{}",
        r.episode,
        r.env,
        r.ext_return,
        r.int_return,
        r.success as u8,
        r.toppled as u8,
        r.steps,
        r.imagined,
        r.itm_nodes,
        r.wall_s,
        r.rollouts,
        r.capped_rollouts
    )
}

/// The `metrics.csv` rows (no header) of episodes that ended in a run's last lockstep past its
/// target. They are not in `metrics.csv`, whose rows are the target's episodes; a resume that
/// raises the target logs those below the new one first.
pub const BEYOND_FILE: &str = "beyond.csv";

/// The rows of `dir`'s [`BEYOND_FILE`] (none when absent), each with its episode index.
pub fn read_beyond(dir: &Path) -> Result<Vec<(usize, String)>> {
    let p = dir.join(BEYOND_FILE);
    if !p.exists() {
        return Ok(Vec::new());
    }
    let text =
        std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
    text.lines()
        .filter(|l| !l.is_empty())
        .enumerate()
        .map(|(i, l)| {
            let e = l
                .split(',')
                .next()
                .and_then(|f| f.parse().ok())
                .with_context(|| format!("{} line {}: no episode index", p.display(), i + 1))?;
            Ok((e, l.to_string()))
        })
        .collect()
}

/// One `eval.csv` row: the mean action's episodes after `episodes` training episodes.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Greedy {
    pub episodes: f64,
    pub success_rate: f64,
    pub mean_return: f64,
}

/// The rows of an `eval.csv` (none when the file is absent: runs of older versions).
pub fn read_greedy(path: &Path) -> Result<Vec<Greedy>> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(Vec::new());
    };
    let rows = read_csv_columns(path, &text, &["episodes", "success_rate", "mean_return"])?;
    Ok(rows
        .into_iter()
        .map(|v| Greedy {
            episodes: v[0],
            success_rate: v[1],
            mean_return: v[2],
        })
        .collect())
}

/// The numeric columns `names` (found by the header's names) of every non-empty data row of
/// the CSV `text` read from `path`, in file order. Errors name the file and the missing column,
/// or the line and field that does not parse.
pub fn read_csv_columns(path: &Path, text: &str, names: &[&str]) -> Result<Vec<Vec<f64>>> {
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let c = names
        .iter()
        .map(|name| {
            header
                .iter()
                .position(|h| h == name)
                .with_context(|| format!("{} has no `{name}` column", path.display()))
        })
        .collect::<Result<Vec<usize>>>()?;
    lines
        .enumerate()
        .filter(|(_, l)| !l.is_empty())
        .map(|(i, line)| {
            let f: Vec<&str> = line.split(',').collect();
            c.iter()
                .map(|&k| {
                    f.get(k).and_then(|v| v.parse().ok()).with_context(|| {
                        format!("{} line {}: bad field {}", path.display(), i + 2, k + 1)
                    })
                })
                .collect()
        })
        .collect()
}

/// One `losses.csv` row ([`LOSSES_HEADER`]): the counts at the step that ended an episode, and
/// the means since the previous row (`crate::run_state::Losses::take_row`).
#[derive(Clone, Debug, PartialEq)]
pub struct LossesRow {
    pub env_steps: u64,
    pub episodes: usize,
    /// rec_loss, critic_loss, latent_critic_loss, actor_loss, latent_live, latent_spread,
    /// latent_cv: each a mean, or empty where the window had none.
    pub means: [String; 7],
    pub ae_updates: u64,
    pub latent_updates: u64,
    pub itm_threshold: f32,
    pub target_updates: u64,
    pub model_steps: u64,
    pub imagined_rejected: u64,
    /// φ had fewer live units than `latent_live_floor` at the row's step (`None` under
    /// `observation = "state"`: an empty field).
    pub latent_low: Option<bool>,
    /// The share of the critic head's 20 hidden units that are > 0 for some environment's φ_t
    /// at the row's step, after its updates (`Trainer::critic_live_units`; 0: V is one constant
    /// where the agent is). `None` leaves the field empty.
    pub critic_live: Option<f32>,
}

/// CSV writers of a run directory, and its TensorBoard event file ([`crate::tensorboard`]): a
/// view of the CSV lines written, from [`RunFiles::start_tensorboard`] on.
pub struct RunFiles {
    pub dir: PathBuf,
    metrics: BufWriter<File>,
    losses: BufWriter<File>,
    eval: BufWriter<File>,
    tb: Option<(crate::tensorboard::EventWriter, crate::tensorboard::View)>,
    /// The `metrics.csv` lines of the lockstep being logged (its events go out with its
    /// `losses.csv` line).
    lockstep: Vec<String>,
    /// How many of [`LOSSES_HEADER`]'s columns `losses.csv` has: all, or fewer where a run was
    /// resumed from a file written before the last ones ([`LOSSES_HEADER_BEFORE_LOW`],
    /// [`LOSSES_HEADER_BEFORE_CRITIC_LIVE`]), which goes on without them.
    losses_columns: usize,
}

/// The literal of [`LOSSES_HEADER_BEFORE_LOW`], for `concat!` in [`LOSSES_HEADER`].
macro_rules! losses_header_before_low {
    () => {
        "env_steps,episodes,rec_loss,critic_loss,latent_critic_loss,actor_loss,ae_updates,latent_updates,latent_live,latent_spread,latent_cv,itm_threshold,target_updates,model_steps,imagined_rejected"
    };
}

/// The header of `losses.csv`: one row per step that ended an episode. The means since the
/// previous row of the losses and of φ's health, the counts since the run began of pixel and
/// latent updates, target updates (`target_updates`), local-model steps (`model_steps`) and
/// imagined rollouts ended at a step that was not stored (`imagined_rejected`: φ̂ or r̂ not
/// finite, or φ̂ matched no node), and the ITM threshold. The last three were added on
/// 2026-12-15 (c235367); readers take columns by name. `latent_low` (2026-12-24, issue 37): 1
/// where φ had fewer live units than `latent_live_floor` at the row's step, else 0 (empty under
/// `observation = "state"`); a resumed run whose file has the header before it
/// ([`LOSSES_HEADER_BEFORE_LOW`]) goes on without the column. `critic_live` (2026-12-25, issue
/// 37): the share of the critic head's 20 hidden units that are > 0 for some environment's φ_t
/// at the row's step ([`LossesRow::critic_live`]); a file with the header before it
/// ([`LOSSES_HEADER_BEFORE_CRITIC_LIVE`]) goes on without it.
pub const LOSSES_HEADER: &str = concat!(losses_header_before_low!(), ",latent_low,critic_live");

/// How many columns [`LOSSES_HEADER`] has.
fn losses_width() -> usize {
    LOSSES_HEADER.split(',').count()
}

/// `losses.csv`'s header before `critic_live` (runs started before 2026-12-25).
pub const LOSSES_HEADER_BEFORE_CRITIC_LIVE: &str =
    concat!(losses_header_before_low!(), ",latent_low");

/// `losses.csv`'s header before `latent_low` (runs started before 2026-12-24).
pub const LOSSES_HEADER_BEFORE_LOW: &str = losses_header_before_low!();

/// The header of `eval.csv`: one row per greedy evaluation (`eval_every`), after `episodes`
/// training episodes and `env_steps` environment steps.
pub const EVAL_HEADER: &str = "episodes,env_steps,success_rate,topple_rate,mean_return,mean_steps";

/// Writes the run's `config.toml` (what the run is: at its start, and again on a resume that
/// changes it).
pub fn write_config(dir: &Path, cfg: &TrainConfig) -> Result<()> {
    crate::checkpoint::write_atomic(dir.join("config.toml"), cfg.to_toml()?.as_bytes())
}

impl RunFiles {
    /// Creates `dir` and writes `config.toml`, and the headers of `metrics.csv`, `losses.csv`
    /// and `eval.csv`.
    pub fn create(dir: &Path, cfg: &TrainConfig) -> Result<Self> {
        std::fs::create_dir_all(dir)
            .with_context(|| format!("cannot create the run directory {}", dir.display()))?;
        write_config(dir, cfg)?;
        let open = |name: &str, header: &str| -> Result<BufWriter<File>> {
            let p = dir.join(name);
            let mut f = BufWriter::new(
                File::create(&p).with_context(|| format!("cannot create {}", p.display()))?,
            );
            writeln!(f, "{header}")?;
            Ok(f)
        };
        let mut files = Self {
            metrics: open("metrics.csv", METRICS_HEADER)?,
            losses: open("losses.csv", LOSSES_HEADER)?,
            eval: open("eval.csv", EVAL_HEADER)?,
            dir: dir.to_path_buf(),
            tb: None,
            lockstep: Vec::new(),
            losses_columns: losses_width(),
        };
        // The headers are in the files from the start (a run read before its first episode).
        files.flush()?;
        Ok(files)
    }

    /// Reopens the files of a run being resumed, keeping the header and the first
    /// `metrics_rows` / `losses_rows` / `eval_rows` rows (rows written after the checkpoint are
    /// redone).
    pub fn reopen(dir: &Path, metrics_rows: u64, losses_rows: u64, eval_rows: u64) -> Result<Self> {
        // Trims a file to its header and first `rows` rows; its writer appends after them.
        let keep = |name: &str, rows: u64| -> Result<BufWriter<File>> {
            let p = dir.join(name);
            let text = std::fs::read_to_string(&p)
                .with_context(|| format!("cannot read {} to resume", p.display()))?;
            let kept: Vec<&str> = text.lines().take(rows as usize + 1).collect();
            anyhow::ensure!(
                kept.len() == rows as usize + 1,
                "{} has {} rows, but the checkpoint counted {rows}",
                p.display(),
                kept.len().saturating_sub(1)
            );
            let mut body = kept.join("\n");
            body.push('\n');
            crate::checkpoint::write_atomic(&p, body.as_bytes())?;
            let f = std::fs::OpenOptions::new()
                .append(true)
                .open(&p)
                .with_context(|| format!("cannot reopen {}", p.display()))?;
            Ok(BufWriter::new(f))
        };
        // `losses.csv`'s layout, before any file is touched: today's or an older one, which is
        // a start of today's (columns are only ever added at the end).
        let p = dir.join("losses.csv");
        let mut header = String::new();
        File::open(&p)
            .and_then(|f| BufReader::new(f).read_line(&mut header))
            .with_context(|| format!("cannot read {} to resume", p.display()))?;
        let header = header.trim_end_matches(['\n', '\r']);
        let losses_columns = header.split(',').count();
        let today: Vec<&str> = LOSSES_HEADER.split(',').collect();
        anyhow::ensure!(
            losses_columns <= today.len() && header == today[..losses_columns].join(","),
            "{}: its header `{header}` is not a layout this version writes (`{LOSSES_HEADER}` \
             or a start of it); resume the run with the version that began it",
            p.display()
        );
        let metrics = keep("metrics.csv", metrics_rows)?;
        let losses = keep("losses.csv", losses_rows)?;
        Ok(Self {
            losses_columns,
            metrics,
            losses,
            eval: keep("eval.csv", eval_rows)?,
            dir: dir.to_path_buf(),
            tb: None,
            lockstep: Vec::new(),
        })
    }

    /// Writes the run's TensorBoard event file afresh from the CSVs as they are now (see
    /// [`crate::tensorboard::rebuild`]; a resume's rows past its checkpoint are already trimmed),
    /// and from here on appends the events of every line written. `envs` is N; `origin` the Unix
    /// time at which the run's training time was 0.
    pub fn start_tensorboard(&mut self, envs: usize, origin: f64) -> Result<()> {
        self.flush()?;
        self.tb = Some(crate::tensorboard::rebuild(&self.dir, envs, origin)?);
        self.lockstep.clear();
        Ok(())
    }

    pub fn episode(&mut self, r: &EpisodeRow) -> Result<()> {
        let line = metrics_line(r);
        writeln!(self.metrics, "{line}")?;
        if self.tb.is_some() {
            self.lockstep.push(line);
        }
        Ok(())
    }

    /// A `metrics.csv` row kept from an earlier call (see [`BEYOND_FILE`]).
    pub fn episode_line(&mut self, line: &str) -> Result<()> {
        writeln!(self.metrics, "{line}")?;
        Ok(())
    }

    /// One `losses.csv` row.
    pub fn losses(&mut self, r: &LossesRow) -> Result<()> {
        let [rec, critic, latent_critic, actor, live, spread, cv] = &r.means;
        let low = r.latent_low.map_or("", |l| if l { "1" } else { "0" });
        let critic_live = r.critic_live.map_or(String::new(), |c| c.to_string());
        let line = format!(
            "{},{},{rec},{critic},{latent_critic},{actor},{},{},{live},{spread},{cv},{},{},{},{},{low},{critic_live}",
            r.env_steps,
            r.episodes,
            r.ae_updates,
            r.latent_updates,
            r.itm_threshold,
            r.target_updates,
            r.model_steps,
            r.imagined_rejected
        );
        // A file of an older layout gets its own columns, the first of today's.
        let line: String = match self.losses_columns {
            n if n == losses_width() => line,
            n => line.split(',').take(n).collect::<Vec<_>>().join(","),
        };
        writeln!(self.losses, "{line}")?;
        if let Some((tb, view)) = &mut self.tb {
            let ended: Vec<&str> = self.lockstep.iter().map(String::as_str).collect();
            tb.write(&view.lockstep(&ended, &line)?)?;
            self.lockstep.clear();
        }
        Ok(())
    }

    /// One `eval.csv` row: after `episodes` training episodes and `env_steps` environment
    /// steps, the greedy evaluation's success rate, topple rate, mean return and mean steps.
    pub fn eval(&mut self, episodes: usize, env_steps: u64, rates: [f64; 4]) -> Result<()> {
        let [success, topple, mean_return, mean_steps] = rates;
        let line = format!("{episodes},{env_steps},{success},{topple},{mean_return},{mean_steps}");
        writeln!(self.eval, "{line}")?;
        if let Some((tb, view)) = &mut self.tb {
            tb.write(&view.eval(&line)?)?;
        }
        Ok(())
    }

    /// Flushes the CSVs and the event file (once per lockstep that ended an episode, so
    /// TensorBoard shows a live run at least once per episode).
    pub fn flush(&mut self) -> Result<()> {
        self.metrics.flush()?;
        self.losses.flush()?;
        self.eval.flush()?;
        if let Some((tb, _)) = &mut self.tb {
            tb.flush()?;
        }
        Ok(())
    }

    /// [`RunFiles::flush`], then fsync of the three files: what a checkpoint about to be written
    /// counts is on disk before it (a crash of the machine, not only of the process, loses no
    /// counted row).
    pub fn sync(&mut self) -> Result<()> {
        self.flush()?;
        for (name, f) in [
            ("metrics.csv", &self.metrics),
            ("losses.csv", &self.losses),
            ("eval.csv", &self.eval),
        ] {
            f.get_ref()
                .sync_data()
                .with_context(|| format!("cannot sync {}", self.dir.join(name).display()))?;
        }
        if let Some((tb, _)) = &mut self.tb {
            tb.sync()?;
        }
        Ok(())
    }
}

/// The lock file of a run directory (see [`lock_run_dir`]).
pub const LOCK_FILE: &str = ".lock";

/// Takes the run directory `dir` for this process: an exclusive lock on `dir/.lock`, held while
/// the returned file lives and released by the OS when the process ends, however it ends. A
/// second process on the same directory (a resume while the killed run's wrapper still runs it,
/// a repeated command) is refused instead of interleaving its rows with the first's.
pub fn lock_run_dir(dir: &Path) -> Result<File> {
    let p = dir.join(LOCK_FILE);
    let f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&p)
        .with_context(|| format!("cannot open the lock file {}", p.display()))?;
    match f.try_lock() {
        Ok(()) => Ok(f),
        Err(std::fs::TryLockError::WouldBlock) => Err(RunDirBusy {
            dir: dir.to_path_buf(),
            lock: p,
        }
        .into()),
        Err(std::fs::TryLockError::Error(e)) => {
            Err(e).with_context(|| format!("cannot lock {}", p.display()))
        }
    }
}

/// [`lock_run_dir`]'s error where another process holds the directory (`reproduce` leaves such
/// a run to it).
#[derive(Debug)]
pub struct RunDirBusy {
    pub dir: std::path::PathBuf,
    pub lock: std::path::PathBuf,
}

impl std::fmt::Display for RunDirBusy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} is in use by another lagrasp process (it holds {}); wait for it or stop it",
            self.dir.display(),
            self.lock.display()
        )
    }
}

impl std::error::Error for RunDirBusy {}

/// Writes the rows of episodes that ended past a finished call's target (`(episode, line)`) to
/// `dir`'s [`BEYOND_FILE`] in episode order (temp file + rename), or removes it when there are
/// none.
pub fn write_beyond(dir: &Path, mut rows: Vec<(usize, String)>) -> Result<()> {
    let p = dir.join(BEYOND_FILE);
    if rows.is_empty() {
        return crate::checkpoint::remove_if_exists(&p);
    }
    rows.sort_by_key(|b| b.0);
    let text: String = rows.iter().map(|b| format!("{}\n", b.1)).collect();
    crate::checkpoint::write_atomic(&p, text.as_bytes())
}

//! `lagrasp report`: Table I, Fig. 4 and Fig. 5 from the metrics of finished runs.
//!
//! It reads every run directory under the given folders (a run is a folder with `config.toml`,
//! `metrics.csv` and the `done.json` of [`crate::reproduce`]), groups the runs by (variant,
//! D_max), and writes:
//! - `table1.md`: learning speed (mean extrinsic return per episode over all episodes) and
//!   convergence (mean over the last `window` episodes), mean ± std over seeds, beside the
//!   paper's Table I;
//! - `fig4.png`: the moving-average return of each Table I variant, mean over seeds ±1 std;
//! - `fig5.png`: the same for LA-imagination at each D_max, with Deep ICAC for reference;
//! - `runs.md`: one row per run (its seed's figures, and how its last episodes ended);
//! - `fig4-greedy.png`: the mean action's success rate at each greedy evaluation of the Table I
//!   variants, mean over seeds ±1 std (when the runs logged `eval.csv`).
//!
//! Runs that logged greedy evaluations (`eval.csv`, `TrainConfig::eval_every`) also get the
//! mean action's success and return at the end (their last evaluation), in both tables.
//!
//! Runs made on other machines merge: pass all their folders.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use crate::config::TrainConfig;
use crate::imagination::ImaginationKind;
use crate::plot::Curve;
pub use crate::run_dir::Greedy;
use crate::run_dir::DONE_FILE;
use crate::run_dir::{read_csv_columns, read_greedy};

/// The paper's Table I (10K episodes, 5 seeds): (learning speed, convergence) of Deep ICAC,
/// + static imagination, + LA-imagination.
pub const PAPER_TABLE1: [(ImaginationKind, f64, f64); 3] = [
    (ImaginationKind::None, -2.039, 5.4),
    (ImaginationKind::Static, -0.548, 8.3),
    (ImaginationKind::La, 5.571, 9.4),
];

/// One finished run: its config and its episodes in order.
#[derive(Clone, Debug)]
pub struct Run {
    pub dir: PathBuf,
    pub cfg: TrainConfig,
    /// ext_return of each episode.
    pub returns: Vec<f64>,
    pub episodes: Vec<Episode>,
    /// The learner at the end (the last row of `losses.csv`), when the run logged it.
    pub end: Option<LearnerEnd>,
    /// Its greedy evaluations in order (`eval.csv`; empty when it logged none).
    pub greedy: Vec<Greedy>,
    /// Its final mean action on held-out glass placements (`held_out.json`), when evaluated.
    pub held_out: Option<HeldOut>,
}

/// The held-out evaluation: master seed of its worlds, which no training run (seeds 1..K) and
/// no greedy evaluation ([`crate::train::EVAL_SEED`]) uses, so its glass placements are ones no
/// episode of any run saw.
pub const HELD_OUT_SEED: u64 = 0x686F_6C64_6F75_7431;
/// Episodes of the held-out evaluation of `reproduce`'s report (issue 18: 200 placements).
pub const HELD_OUT_EPISODES: usize = 200;
/// Where a run keeps its held-out evaluation.
pub const HELD_OUT_FILE: &str = "held_out.json";

/// A run's final mean action (its `policy.bin`, no noise, no learning) on `episodes` episodes
/// of worlds seeded by [`HELD_OUT_SEED`], on the run's own `scene.toml`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HeldOut {
    pub seed: u64,
    pub episodes: usize,
    pub success_rate: f64,
    pub topple_rate: f64,
    pub mean_return: f64,
    /// The share of episodes in which the arm never left its start ([`PARKED_TOL_DEG`];
    /// `Tracer::parked_share`): the greedy policy's fixed point
    /// (docs/history/2026-12-17-why-v7-runs-park.md). `None` in files written before it existed,
    /// which are then evaluated again.
    #[serde(default)]
    pub parked_rate: Option<f64>,
    /// The same placements under §V's exploration noise σ = [`HELD_OUT_NOISE`] around the
    /// mean action (`eval --noise`): what the policy is worth as it behaves in training.
    /// `None` in files written before it existed (2026-12-21), which are then evaluated again.
    #[serde(default)]
    pub noisy: Option<HeldOutNoisy>,
    /// The CRC-32 of the `policy.bin` evaluated: a file whose CRC differs from the run's policy
    /// now (a run resumed past its evaluation) is evaluated again. `None` in files written
    /// before it existed (2026-12-25), which are trusted where the run has `done.json` (a
    /// finished `reproduce` run: its policy no longer changes) and evaluated again otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy_crc: Option<u32>,
}

impl HeldOut {
    /// Whether this saved evaluation stands for the run's policy now: `episodes` episodes of
    /// [`HELD_OUT_SEED`] with both noise levels and the parked share, of the `policy.bin` whose
    /// CRC is `policy_crc` (a file without a CRC: where the run is `finished`).
    fn is_current(&self, episodes: usize, policy_crc: Option<u32>, finished: bool) -> bool {
        let same_policy = match self.policy_crc {
            Some(crc) => policy_crc.is_none_or(|now| now == crc),
            None => finished,
        };
        self.seed == HELD_OUT_SEED
            && self.episodes == episodes
            && self.parked_rate.is_some()
            && self.noisy.is_some()
            && same_policy
    }
}

/// A held-out evaluation under exploration noise ([`HeldOut::noisy`]).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HeldOutNoisy {
    pub sigma: f32,
    pub success_rate: f64,
    pub topple_rate: f64,
    pub mean_return: f64,
    pub parked_rate: f64,
}

/// σ of the noisy held-out evaluation (§V's exploration noise).
pub const HELD_OUT_NOISE: f32 = 0.35;

/// An episode is parked when the shoulder stays within this many degrees of its start.
pub const PARKED_TOL_DEG: f32 = 1.0;

/// The held-out evaluation of the run in `dir`'s policy: read from its `held_out.json` when
/// that has `episodes` episodes of [`HELD_OUT_SEED`] (and a parked rate) of the policy now in
/// `policy.bin` ([`HeldOut::policy_crc`]), else run on the CPU and saved there.
/// `None` when `episodes` is 0 or the run has no `policy.bin` or `scene.toml`.
pub fn held_out(dir: &Path, episodes: usize) -> Result<Option<HeldOut>> {
    let file = dir.join(HELD_OUT_FILE);
    let policy_file = dir.join(crate::run_dir::POLICY_FILE);
    let scene_file = dir.join(crate::run_dir::SCENE_FILE);
    let policy_crc = match std::fs::read(&policy_file) {
        Ok(bytes) => Some(crc32fast::hash(&bytes)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", policy_file.display())),
    };
    if let Ok(text) = std::fs::read_to_string(&file) {
        let h: HeldOut =
            serde_json::from_str(&text).with_context(|| format!("invalid {}", file.display()))?;
        let finished = dir.join(crate::run_dir::DONE_FILE).exists();
        if h.is_current(episodes, policy_crc, finished) {
            return Ok(Some(h));
        }
    }
    let Some(policy_crc) = policy_crc else {
        return Ok(None);
    };
    if episodes == 0 || !scene_file.exists() {
        return Ok(None);
    }
    let scene = crate::scene::SceneSpec::load(&scene_file)?;
    let device = crate::gpu::ComputeDevice::Cpu;
    let learner = crate::run_dir::load_policy(dir, &device)?;
    let mut policy = crate::eval::EvalPolicy::Learned {
        learner: Box::new(learner),
        renderer: Box::new(crate::render::Renderer::new(&device, &scene)?),
        frames: Vec::new(),
        state: crate::config::TrainConfig::state_spec_of_run(dir)?,
    };
    // The mean action, then the same placements under σ = 0.35 (one seeded noise stream).
    let mut eval_at = |sigma: f32| -> Result<(crate::eval::EvalSummary, f64)> {
        let mut tracer = crate::eval::Tracer::new(None);
        let mut noise = crate::eval::ActionNoise::new(sigma, HELD_OUT_SEED);
        let rec =
            crate::eval::run_episodes_with(&scene, episodes, 8, HELD_OUT_SEED, 0, |env, out| {
                policy.act(env, out)?;
                noise.apply(out);
                tracer.record(env, out)
            })?;
        let parked = tracer.parked_share(&rec, PARKED_TOL_DEG);
        Ok((crate::eval::EvalSummary::from_records(&rec), parked))
    };
    let (e, parked) = eval_at(0.0)?;
    let (noisy, noisy_parked) = eval_at(HELD_OUT_NOISE)?;
    let h = HeldOut {
        seed: HELD_OUT_SEED,
        episodes,
        success_rate: e.success_rate,
        topple_rate: e.topple_rate,
        mean_return: e.mean_return,
        parked_rate: Some(parked),
        noisy: Some(HeldOutNoisy {
            sigma: HELD_OUT_NOISE,
            success_rate: noisy.success_rate,
            topple_rate: noisy.topple_rate,
            mean_return: noisy.mean_return,
            parked_rate: noisy_parked,
        }),
        policy_crc: Some(policy_crc),
    };
    crate::checkpoint::write_atomic(&file, serde_json::to_string_pretty(&h)?.as_bytes())?;
    Ok(Some(h))
}

/// The last `losses.csv` row's signs of a learner that went blind or diverged.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LearnerEnd {
    /// `latent_cv`: φ's spread across the batch relative to its mean magnitude (≈ 0: every
    /// frame maps to one latent, the encoder is blind).
    pub latent_cv: f64,
    /// `latent_critic_loss`: the critic's TD loss on B_latent (it grows without bound when the
    /// critic diverges on imagined transitions).
    pub latent_critic_loss: f64,
    /// `latent_live`: the share of φ's 16 units above 0 for some frame (a ReLU unit that is 0
    /// for every frame is dead: it carries nothing and gets no gradient).
    pub latent_live: f64,
}

/// The `metrics.csv` columns of one episode that the per-run table reads.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Episode {
    pub success: bool,
    pub toppled: bool,
    pub steps: f64,
    pub int_return: f64,
    pub imagined: f64,
    pub itm_nodes: f64,
    /// `rollouts` and `capped_rollouts` (`None` in runs older than edad5d5 (2026-12-13), whose
    /// `metrics.csv` lacks them).
    pub rollouts: Option<(f64, f64)>,
}

/// Reads the finished runs under each of `dirs` (the folders themselves, their `runs/`
/// subfolder, or their direct subfolders), each with its [`held_out`] evaluation of
/// `held_out_episodes` episodes (0: none).
pub fn load_runs(dirs: &[PathBuf], held_out_episodes: usize) -> Result<Vec<Run>> {
    let mut candidates = Vec::new();
    for d in dirs {
        anyhow::ensure!(d.is_dir(), "{} is not a directory", d.display());
        candidates.push(d.clone());
        for sub in [d.clone(), d.join("runs")] {
            if let Ok(rd) = std::fs::read_dir(&sub) {
                for e in rd.flatten() {
                    if e.path().is_dir() {
                        candidates.push(e.path());
                    }
                }
            }
        }
    }
    candidates.sort();
    candidates.dedup();
    let mut runs = Vec::new();
    for dir in candidates {
        if !dir.join(DONE_FILE).exists() {
            continue;
        }
        let cfg = TrainConfig::load(&dir.join("config.toml"))?;
        let metrics = dir.join("metrics.csv");
        let (returns, episodes) = read_metrics(&metrics)?;
        anyhow::ensure!(
            returns.len() == cfg.episodes,
            "{} has {} episodes, but its run finished with `episodes` = {} in config.toml",
            metrics.display(),
            returns.len(),
            cfg.episodes
        );
        let end = read_learner_end(&dir.join("losses.csv"));
        let greedy = read_greedy(&dir.join("eval.csv"))?;
        let held_out = held_out(&dir, held_out_episodes)?;
        runs.push(Run {
            dir,
            cfg,
            returns,
            episodes,
            end,
            greedy,
            held_out,
        });
    }
    // One run per (variant, D_max, seed), and one episode count per (variant, D_max): folders
    // from several machines merge, they must not double-count or mix protocols.
    let mut seen: BTreeMap<(String, usize, u64), &Path> = BTreeMap::new();
    let mut episodes: BTreeMap<(String, usize), (usize, &Path)> = BTreeMap::new();
    for r in &runs {
        let (v, d) = (r.cfg.variant.name().to_string(), r.cfg.world_model.d_max);
        if let Some(other) = seen.insert((v.clone(), d, r.cfg.seed), &r.dir) {
            anyhow::bail!(
                "{} and {} are both the {v} run with D_max {d} and seed {}: report each once",
                other.display(),
                r.dir.display(),
                r.cfg.seed
            );
        }
        let (e, first) = *episodes
            .entry((v.clone(), d))
            .or_insert((r.cfg.episodes, &r.dir));
        anyhow::ensure!(
            e == r.cfg.episodes,
            "{} ran {} episodes but {} ran {e}: runs of one protocol only",
            r.dir.display(),
            r.cfg.episodes,
            first.display()
        );
    }
    Ok(runs)
}

/// Writes the TensorBoard event file of every finished run under `dirs` (found as by
/// [`load_runs`]) that has none ([`crate::tensorboard::write_if_missing`]); returns the run
/// directories it wrote one for.
pub fn tensorboard(dirs: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut wrote = Vec::new();
    for run in load_runs(dirs, 0)? {
        if crate::tensorboard::write_if_missing(&run.dir, run.cfg.envs)? {
            wrote.push(run.dir);
        }
    }
    Ok(wrote)
}

/// The rows of a `metrics.csv` in episode order: ext_return, and the rest of [`Episode`].
fn read_metrics(path: &Path) -> Result<(Vec<f64>, Vec<Episode>)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut columns = vec![
        "episode",
        "ext_return",
        "success",
        "toppled",
        "steps",
        "int_return",
        "imagined",
        "itm_nodes",
    ];
    let header = text.lines().next().unwrap_or("");
    let with_rollouts = header.split(',').any(|h| h == "rollouts");
    if with_rollouts {
        columns.extend(["rollouts", "capped_rollouts"]);
    }
    let mut rows: Vec<(u64, f64, Episode)> = read_csv_columns(path, &text, &columns)?
        .into_iter()
        .map(|v| {
            let e = Episode {
                success: v[2] != 0.0,
                toppled: v[3] != 0.0,
                steps: v[4],
                int_return: v[5],
                imagined: v[6],
                itm_nodes: v[7],
                rollouts: with_rollouts.then(|| (v[8], v[9])),
            };
            (v[0] as u64, v[1], e)
        })
        .collect();
    rows.sort_by_key(|r| r.0);
    Ok(rows.into_iter().map(|r| (r.1, r.2)).unzip())
}

/// [`LearnerEnd`] from the last row of a `losses.csv` that has both columns filled; `None` when
/// the file, a column or a value is missing (runs of older versions, or too short to log).
fn read_learner_end(path: &Path) -> Option<LearnerEnd> {
    let text = std::fs::read_to_string(path).ok()?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next()?.split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name);
    let (cv, lc, live) = (
        col("latent_cv")?,
        col("latent_critic_loss")?,
        col("latent_live")?,
    );
    let last: Vec<&str> = lines.rfind(|l| !l.is_empty())?.split(',').collect();
    let value = |k: usize| last.get(k).and_then(|v| v.parse::<f64>().ok());
    Some(LearnerEnd {
        latent_cv: value(cv)?,
        latent_critic_loss: value(lc)?,
        latent_live: value(live)?,
    })
}

/// Mean and sample standard deviation (0 for one value).
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n.max(1.0);
    if v.len() < 2 {
        return (m, 0.0);
    }
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0);
    (m, var.sqrt())
}

/// Trailing moving average over `w` episodes (shorter windows at the start).
pub fn moving_average(v: &[f64], w: usize) -> Vec<f64> {
    let w = w.max(1);
    let mut out = Vec::with_capacity(v.len());
    let mut sum = 0.0;
    for i in 0..v.len() {
        sum += v[i];
        if i >= w {
            sum -= v[i - w];
        }
        out.push(sum / (i + 1).min(w) as f64);
    }
    out
}

/// Runs grouped by (variant, D_max), each group's runs sorted by seed.
type Groups<'a> = BTreeMap<(String, usize), Vec<&'a Run>>;

fn group(runs: &[Run]) -> Groups<'_> {
    let mut g: Groups = BTreeMap::new();
    for r in runs {
        g.entry((r.cfg.variant.name().to_string(), r.cfg.world_model.d_max))
            .or_default()
            .push(r);
    }
    for v in g.values_mut() {
        v.sort_by_key(|r| r.cfg.seed);
    }
    g
}

/// One row of Table I for one group: per-seed learning speed and convergence.
#[derive(Clone, Debug)]
pub struct Scores {
    pub seeds: usize,
    pub episodes: usize,
    pub speed: (f64, f64),
    pub convergence: (f64, f64),
    /// The mean action's success rate and return at the end (each seed's last greedy
    /// evaluation), mean ± std over seeds; `None` unless every seed logged one.
    pub greedy: Option<((f64, f64), (f64, f64))>,
}

/// Learning speed and convergence of a group, mean ± std over its seeds. The runs are cut to
/// the shortest one so every seed covers the same episodes.
pub fn scores(runs: &[&Run], window: usize) -> Scores {
    let episodes = runs.iter().map(|r| r.returns.len()).min().unwrap_or(0);
    let speed: Vec<f64> = runs
        .iter()
        .map(|r| mean_std(&r.returns[..episodes]).0)
        .collect();
    let w = window.min(episodes).max(1);
    let conv: Vec<f64> = runs
        .iter()
        .map(|r| mean_std(&r.returns[episodes.saturating_sub(w)..episodes]).0)
        .collect();
    let last: Option<Vec<Greedy>> = runs.iter().map(|r| r.greedy.last().copied()).collect();
    let greedy = last.filter(|l| !l.is_empty()).map(|l| {
        let success: Vec<f64> = l.iter().map(|g| 100.0 * g.success_rate).collect();
        let ret: Vec<f64> = l.iter().map(|g| g.mean_return).collect();
        (mean_std(&success), mean_std(&ret))
    });
    Scores {
        seeds: runs.len(),
        episodes,
        speed: mean_std(&speed),
        convergence: mean_std(&conv),
        greedy,
    }
}

/// Table I as markdown: ours (mean ± std over seeds) beside the paper's.
pub fn table1(runs: &[Run], d_max: usize, window: usize) -> String {
    let g = group(runs);
    let mut cols = Vec::new();
    let mut members: Vec<(ImaginationKind, Vec<&Run>)> = Vec::new();
    for (kind, p_speed, p_conv) in PAPER_TABLE1 {
        let key = (
            kind.name().to_string(),
            if kind == ImaginationKind::None {
                // Deep ICAC does not imagine: any D_max it was run with.
                g.keys()
                    .find(|k| k.0 == "none")
                    .map(|k| k.1)
                    .unwrap_or(d_max)
            } else {
                d_max
            },
        );
        cols.push((
            kind,
            g.get(&key).map(|r| scores(r, window)),
            p_speed,
            p_conv,
        ));
        members.push((kind, g.get(&key).cloned().unwrap_or_default()));
    }
    let fmt = |s: &Option<Scores>, f: fn(&Scores) -> (f64, f64)| match s {
        Some(s) => {
            let (m, sd) = f(s);
            format!("{m:.3} ± {sd:.3}")
        }
        None => "—".to_string(),
    };
    let mut t = String::new();
    t.push_str("| | Deep ICAC | + static imagination | + LA-imagination |\n|---|---|---|---|\n");
    let row = |t: &mut String, name: &str, cells: Vec<String>| {
        t.push_str(&format!("| {name} | {} |\n", cells.join(" | ")));
    };
    row(
        &mut t,
        "learning speed, ours (mean return per episode, all episodes)",
        cols.iter().map(|c| fmt(&c.1, |s| s.speed)).collect(),
    );
    row(
        &mut t,
        "learning speed, paper",
        cols.iter().map(|c| format!("{:.3}", c.2)).collect(),
    );
    row(
        &mut t,
        &format!("convergence, ours (mean over the last {window} episodes)"),
        cols.iter().map(|c| fmt(&c.1, |s| s.convergence)).collect(),
    );
    row(
        &mut t,
        "convergence, paper (last 100 of 10K)",
        cols.iter().map(|c| format!("{:.1}", c.3)).collect(),
    );
    if cols
        .iter()
        .any(|c| c.1.as_ref().is_some_and(|s| s.greedy.is_some()))
    {
        row(
            &mut t,
            "mean action at the end, ours: success, return (each seed's last greedy evaluation)",
            cols.iter()
                .map(|c| match c.1.as_ref().and_then(|s| s.greedy) {
                    Some(((sm, ss), (rm, rs))) => {
                        format!("{sm:.1} ± {ss:.1}%, {rm:.2} ± {rs:.2}")
                    }
                    None => "—".into(),
                })
                .collect(),
        );
    }
    row(
        &mut t,
        "seeds × episodes, ours",
        cols.iter()
            .map(|c| match &c.1 {
                Some(s) => format!("{} × {}", s.seeds, s.episodes),
                None => "—".into(),
            })
            .collect(),
    );
    t.push_str(&format!(
        "\nD_max = {d_max} for static and LA. Ours: mean ± sample std over seeds of each seed's \
         figure. Paper: Table I (10K episodes, 5 seeds).\n"
    ));
    t.push_str(&comparisons(&members, window));
    t
}

/// Per-seed learning speed and convergence of a group, by seed, over its first `episodes`.
fn per_seed(runs: &[&Run], episodes: usize, window: usize) -> BTreeMap<u64, (f64, f64)> {
    let w = window.min(episodes).max(1);
    runs.iter()
        .filter(|r| r.returns.len() >= episodes)
        .map(|r| {
            let speed = mean_std(&r.returns[..episodes]).0;
            let conv = mean_std(&r.returns[episodes.saturating_sub(w)..episodes]).0;
            (r.cfg.seed, (speed, conv))
        })
        .collect()
}

/// LA against Deep ICAC and against static: the paired t over the seeds both ran (each seed's
/// difference), and Welch's t over all their seeds, for learning speed and convergence. A
/// markdown section; "—" where a t is undefined (fewer than 2 seeds, or no spread).
fn comparisons(members: &[(ImaginationKind, Vec<&Run>)], window: usize) -> String {
    let find = |k: ImaginationKind| members.iter().find(|m| m.0 == k).map(|m| &m.1);
    let (Some(la), Some(none), Some(st)) = (
        find(ImaginationKind::La),
        find(ImaginationKind::None),
        find(ImaginationKind::Static),
    ) else {
        return String::new();
    };
    let fmt = |t: Option<f64>| t.map_or("—".to_string(), |t| format!("{t:.2}"));
    let mut out = String::from(
        "\n| LA against | learning speed: paired t (seeds), Welch t | convergence: paired t, \
         Welch t |\n|---|---|---|\n",
    );
    for (name, other) in [("Deep ICAC", none), ("static", st)] {
        let episodes = la
            .iter()
            .chain(other.iter())
            .map(|r| r.returns.len())
            .min()
            .unwrap_or(0);
        if episodes == 0 {
            continue;
        }
        let a = per_seed(la, episodes, window);
        let b = per_seed(other, episodes, window);
        let pairs: Vec<((f64, f64), (f64, f64))> = a
            .iter()
            .filter_map(|(seed, x)| b.get(seed).map(|y| (*x, *y)))
            .collect();
        let col = |f: fn(&(f64, f64)) -> f64| {
            let pa: Vec<f64> = pairs.iter().map(|p| f(&p.0)).collect();
            let pb: Vec<f64> = pairs.iter().map(|p| f(&p.1)).collect();
            let wa: Vec<f64> = a.values().map(f).collect();
            let wb: Vec<f64> = b.values().map(f).collect();
            format!(
                "{} ({}), {}",
                fmt(paired_t(&pa, &pb)),
                pairs.len(),
                fmt(welch_t(&wa, &wb))
            )
        };
        out.push_str(&format!(
            "| {name} | {} | {} |\n",
            col(|x| x.0),
            col(|x| x.1)
        ));
    }
    out.push_str(&format!(
        "\nt > 0: LA ahead. Each seed's figures over the episodes both groups' runs cover \
         (convergence: the last {window} of them); paired over the seeds both ran.\n"
    ));
    out
}

/// The paired t of a − b: mean difference over its standard error (`None` with fewer than 2
/// pairs or no spread).
pub fn paired_t(a: &[f64], b: &[f64]) -> Option<f64> {
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    if d.len() < 2 {
        return None;
    }
    let (m, sd) = mean_std(&d);
    (sd > 0.0).then(|| m / (sd / (d.len() as f64).sqrt()))
}

/// Welch's t of a against b: (mean a − mean b) / sqrt(s_a²/n_a + s_b²/n_b) (`None` with fewer
/// than 2 values on a side or no spread).
pub fn welch_t(a: &[f64], b: &[f64]) -> Option<f64> {
    if a.len() < 2 || b.len() < 2 {
        return None;
    }
    let ((ma, sa), (mb, sb)) = (mean_std(a), mean_std(b));
    let se = (sa * sa / a.len() as f64 + sb * sb / b.len() as f64).sqrt();
    (se > 0.0).then(|| (ma - mb) / se)
}

/// One row per run, sorted by (variant, D_max, seed): its learning speed and convergence (the
/// figures Table I averages), and over the last `window` episodes the success and topple rates,
/// the mean episode length, r_int per real step, imagined transitions per real step, the mean
/// depth of the imagined rollouts and the share of them that reached D_max, the ITM's nodes at
/// the end, the learner's [`LearnerEnd`] (live φ units of 16), and the mean action's success
/// and return in its last greedy evaluation (— when not logged), and on the held-out placements
/// ([`held_out`]; — when not evaluated).
pub fn runs_table(runs: &[Run], window: usize) -> String {
    let mut t = format!(
        "| run | learning speed | convergence | last {window}: success | topple | steps per \
         episode | r_int per step | imagined per step | rollout depth: mean, reaching D_max | \
         ITM nodes at the end | live φ units at the end | φ spread (latent_cv) at the end | \
         latent critic loss at the end | mean action at the end: success (return) | \
         held-out: success (return), parked | held-out σ = 0.35: success, topple, parked |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    );
    for (_, group) in group(runs) {
        for r in group {
            let n = r.returns.len();
            let w = window.min(n).max(1);
            let last = &r.episodes[n.saturating_sub(w)..];
            let k = last.len().max(1) as f64;
            let steps: f64 = last.iter().map(|e| e.steps).sum();
            let per_step =
                |f: fn(&Episode) -> f64| last.iter().map(f).sum::<f64>() / steps.max(1.0);
            let share =
                |f: fn(&Episode) -> bool| 100.0 * last.iter().filter(|e| f(e)).count() as f64 / k;
            let (live, cv, lc) = r.end.map_or(("—".into(), "—".into(), "—".into()), |e| {
                (
                    format!(
                        "{:.0}",
                        e.latent_live * crate::world_model::LATENT_DIM as f64
                    ),
                    format!("{:.2e}", e.latent_cv),
                    format!("{:.3}", e.latent_critic_loss),
                )
            });
            let depth = rollout_depth(last);
            let greedy = r.greedy.last().map_or("—".into(), |g| {
                format!("{:.0}% ({:+.2})", 100.0 * g.success_rate, g.mean_return)
            });
            let held = r.held_out.map_or("—".into(), |h| {
                let parked = h
                    .parked_rate
                    .map_or("—".into(), |p| format!("{:.0}%", 100.0 * p));
                format!(
                    "{:.0}% ({:+.2}), {parked}",
                    100.0 * h.success_rate,
                    h.mean_return
                )
            });
            let noisy = r.held_out.and_then(|h| h.noisy).map_or("—".into(), |h| {
                format!(
                    "{:.0}%, {:.0}%, {:.0}%",
                    100.0 * h.success_rate,
                    100.0 * h.topple_rate,
                    100.0 * h.parked_rate
                )
            });
            t.push_str(&format!(
                "| {} | {:.3} | {:.3} | {:.0}% | {:.0}% | {:.1} | {:.3} | {:.2} | {depth} | {} | {live} | {cv} | {lc} | {greedy} | {held} | {noisy} |\n",
                r.dir.file_name().map_or_else(
                    || r.dir.display().to_string(),
                    |f| f.to_string_lossy().into_owned()
                ),
                mean_std(&r.returns).0,
                mean_std(&r.returns[n.saturating_sub(w)..]).0,
                share(|e| e.success),
                share(|e| e.toppled),
                steps / k,
                per_step(|e| e.int_return),
                per_step(|e| e.imagined),
                last.last().map_or(0.0, |e| e.itm_nodes),
            ));
        }
    }
    t
}

/// The mean depth of `episodes`' imagined rollouts and the share of them that reached D_max,
/// as a runs.md cell: "—" when `metrics.csv` has no rollout counts, "no rollouts" when none.
fn rollout_depth(episodes: &[Episode]) -> String {
    let counts: Option<Vec<(f64, f64)>> = episodes.iter().map(|e| e.rollouts).collect();
    let Some(counts) = counts else {
        return "—".into();
    };
    let rollouts: f64 = counts.iter().map(|c| c.0).sum();
    if rollouts == 0.0 {
        return "no rollouts".into();
    }
    let capped: f64 = counts.iter().map(|c| c.1).sum();
    let imagined: f64 = episodes.iter().map(|e| e.imagined).sum();
    format!(
        "{:.2}, {:.0}%",
        imagined / rollouts,
        100.0 * capped / rollouts
    )
}

/// The label of a curve of `seeds` runs.
fn seeds_label(label: &str, seeds: usize) -> String {
    match seeds {
        1 => format!("{label} (1 seed)"),
        n => format!("{label} ({n} seeds)"),
    }
}

/// The smoothed mean ± std curve of a group.
pub fn curve(label: &str, runs: &[&Run], smoothing: usize) -> Curve {
    let episodes = runs.iter().map(|r| r.returns.len()).min().unwrap_or(0);
    let smoothed: Vec<Vec<f64>> = runs
        .iter()
        .map(|r| moving_average(&r.returns[..episodes], smoothing))
        .collect();
    let (mut mean, mut std) = (Vec::new(), Vec::new());
    for i in 0..episodes {
        let col: Vec<f64> = smoothed.iter().map(|s| s[i]).collect();
        let (m, s) = mean_std(&col);
        mean.push(m);
        std.push(s);
    }
    Curve {
        label: seeds_label(label, runs.len()),
        x: (0..episodes).map(|i| i as f64).collect(),
        mean,
        std,
    }
}

/// The mean action's success rate in % at each greedy evaluation, mean ± std over the group's
/// seeds, at the episode marks every seed evaluated at; `None` when they share none.
pub fn greedy_curve(label: &str, runs: &[&Run]) -> Option<Curve> {
    let at = |r: &Run, mark: f64| r.greedy.iter().find(|g| g.episodes == mark).copied();
    let (mut x, mut mean, mut std) = (Vec::new(), Vec::new(), Vec::new());
    for g in &runs.first()?.greedy {
        let col: Option<Vec<f64>> = runs
            .iter()
            .map(|r| at(r, g.episodes).map(|h| 100.0 * h.success_rate))
            .collect();
        if let Some(col) = col {
            let (m, s) = mean_std(&col);
            x.push(g.episodes);
            mean.push(m);
            std.push(s);
        }
    }
    (!x.is_empty()).then(|| Curve {
        label: seeds_label(label, runs.len()),
        x,
        mean,
        std,
    })
}

/// The figure of the Table I variants' greedy evaluations (not in the paper).
pub const GREEDY_FIGURE: &str = "fig4-greedy.png";

/// What a report takes from its protocol (`crate::reproduce::Preset::protocol`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Protocol {
    /// D_max of Table I's static and LA rows.
    pub d_max: usize,
    /// Moving-average window of Fig. 4 and 5, in episodes.
    pub smoothing: usize,
    /// Episodes at the end over which convergence is measured (Table I).
    pub convergence_window: usize,
}

/// Writes `table1.md`, `runs.md`, `fig4.png` and `fig5.png` into `out` from the finished runs
/// under `dirs`, and [`GREEDY_FIGURE`] when the runs logged greedy evaluations, for the
/// `protocol` they ran. Each run gets a [`held_out`] evaluation of `held_out_episodes` episodes
/// (0: none), computed once and kept in its folder.
pub fn report(
    dirs: &[PathBuf],
    out: &Path,
    protocol: &Protocol,
    held_out_episodes: usize,
) -> Result<ReportSummary> {
    let runs = load_runs(dirs, held_out_episodes)?;
    anyhow::ensure!(
        !runs.is_empty(),
        "no finished runs (folders with {DONE_FILE}) under {}",
        dirs.iter()
            .map(|d| d.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let table = table1(&runs, protocol.d_max, protocol.convergence_window);
    crate::checkpoint::write_atomic(out.join("table1.md"), table.as_bytes())?;
    crate::checkpoint::write_atomic(
        out.join("runs.md"),
        runs_table(&runs, protocol.convergence_window).as_bytes(),
    )?;

    let g = group(&runs);
    let label = |v: &str| match v {
        "none" => "Deep ICAC".to_string(),
        "static" => "+ static imagination".to_string(),
        _ => "+ LA-imagination".to_string(),
    };
    let none_key = g.keys().find(|k| k.0 == "none").cloned();
    let (mut fig4, mut greedy) = (Vec::new(), Vec::new());
    for v in ["none", "static", "la"] {
        let key = if v == "none" {
            none_key.clone()
        } else {
            Some((v.to_string(), protocol.d_max))
        };
        if let Some(r) = key.and_then(|k| g.get(&k)) {
            fig4.push(curve(&label(v), r, protocol.smoothing));
            greedy.extend(greedy_curve(&label(v), r));
        }
    }
    let mut fig5 = Vec::new();
    if let Some(r) = none_key.as_ref().and_then(|k| g.get(k)) {
        fig5.push(curve("Deep ICAC", r, protocol.smoothing));
    }
    for ((v, d), r) in &g {
        if v == "la" {
            fig5.push(curve(&format!("LA, D_max = {d}"), r, protocol.smoothing));
        }
    }
    let title4 = format!(
        "Fig. 4: episode return, {}-episode moving average, mean ± 1 std",
        protocol.smoothing
    );
    let y_return = "extrinsic return per episode";
    crate::plot::curves(&out.join("fig4.png"), &title4, y_return, &fig4)?;
    if !greedy.is_empty() {
        crate::plot::curves(
            &out.join(GREEDY_FIGURE),
            "The mean action's success in the greedy evaluations, mean ± 1 std",
            "success rate of the mean action (%)",
            &greedy,
        )?;
    }
    let title5 = format!(
        "Fig. 5: LA-imagination by D_max, {}-episode moving average",
        protocol.smoothing
    );
    crate::plot::curves(&out.join("fig5.png"), &title5, y_return, &fig5)?;
    let mut files = vec!["table1.md", "runs.md", "fig4.png"];
    if !greedy.is_empty() {
        files.push(GREEDY_FIGURE);
    }
    files.push("fig5.png");
    Ok(ReportSummary {
        runs: runs.len(),
        table,
        files,
    })
}

/// What `report` wrote.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ReportSummary {
    pub runs: usize,
    pub table: String,
    /// The files written into `out`, by name.
    pub files: Vec<&'static str>,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A saved held-out evaluation stands only for the policy it evaluated: a run resumed past
    /// it (another `policy.bin`) is evaluated again, and a file from before the CRC only where
    /// the run is finished.
    #[test]
    fn a_held_out_file_stands_for_its_own_policy_only() {
        let h = |policy_crc| HeldOut {
            seed: HELD_OUT_SEED,
            episodes: 200,
            success_rate: 0.5,
            topple_rate: 0.1,
            mean_return: 1.0,
            parked_rate: Some(0.0),
            noisy: Some(HeldOutNoisy {
                sigma: HELD_OUT_NOISE,
                success_rate: 0.3,
                topple_rate: 0.2,
                mean_return: 1.0,
                parked_rate: 0.0,
            }),
            policy_crc,
        };
        assert!(h(Some(7)).is_current(200, Some(7), false));
        assert!(!h(Some(7)).is_current(200, Some(8), true));
        assert!(!h(Some(7)).is_current(100, Some(7), true));
        assert!(h(None).is_current(200, Some(8), true));
        assert!(!h(None).is_current(200, Some(8), false));
        let no_noise = HeldOut {
            noisy: None,
            ..h(Some(7))
        };
        assert!(!no_noise.is_current(200, Some(7), true));
        let text = serde_json::to_string(&h(Some(7))).unwrap();
        assert_eq!(serde_json::from_str::<HeldOut>(&text).unwrap(), h(Some(7)));
    }

    #[test]
    fn paired_and_welch_t_by_hand() {
        // Differences 1, 2, 2: mean 5/3, sd 1/√3, t = (5/3) / (1/3) = 5.
        let (a, b) = ([1.0, 2.0, 3.0], [0.0, 0.0, 1.0]);
        assert!((paired_t(&a, &b).unwrap() - 5.0).abs() < 1e-12);
        // Means 2 and 1/3, variances 1 and 1/3: se = √(1/3 + 1/9) = 2/3, t = 2.5.
        assert!((welch_t(&a, &b).unwrap() - 2.5).abs() < 1e-12);
        assert_eq!(paired_t(&[1.0], &[0.0]), None);
        assert_eq!(welch_t(&[1.0, 1.0], &[1.0, 1.0]), None);
    }

    #[test]
    fn moving_average_and_mean_std() {
        assert_eq!(
            moving_average(&[1.0, 2.0, 3.0, 4.0], 2),
            vec![1.0, 1.5, 2.5, 3.5]
        );
        let (m, s) = mean_std(&[1.0, 2.0, 3.0]);
        assert!((m - 2.0).abs() < 1e-12 && (s - 1.0).abs() < 1e-12);
        assert_eq!(mean_std(&[5.0]), (5.0, 0.0));
    }

    /// The per-run table's figures, by hand: 4 episodes, window 2 (the last two: a grasp in 4
    /// steps and a topple in 6).
    #[test]
    fn runs_table_summarises_the_last_episodes() {
        let ep = |success, toppled, steps: f64| Episode {
            success,
            toppled,
            steps,
            int_return: steps * 0.5,
            imagined: steps * 2.0,
            itm_nodes: 3.0,
            rollouts: Some((steps / 2.0, 1.0)),
        };
        let run = Run {
            dir: PathBuf::from("runs/la-d7-s1"),
            cfg: TrainConfig::default(),
            returns: vec![0.0, 0.0, 10.0, -10.0],
            episodes: vec![
                ep(false, false, 50.0),
                ep(false, false, 50.0),
                ep(true, false, 4.0),
                ep(false, true, 6.0),
            ],
            end: Some(LearnerEnd {
                latent_cv: 0.0123,
                latent_critic_loss: 697.25,
                latent_live: 0.3125,
            }),
            greedy: vec![
                Greedy {
                    episodes: 2.0,
                    success_rate: 0.0,
                    mean_return: 0.0,
                },
                Greedy {
                    episodes: 4.0,
                    success_rate: 0.625,
                    mean_return: 3.5,
                },
            ],
            held_out: Some(HeldOut {
                seed: HELD_OUT_SEED,
                episodes: 200,
                success_rate: 0.4,
                topple_rate: 0.1,
                mean_return: 2.25,
                parked_rate: Some(0.35),
                noisy: Some(HeldOutNoisy {
                    sigma: HELD_OUT_NOISE,
                    success_rate: 0.3,
                    topple_rate: 0.2,
                    mean_return: 1.0,
                    parked_rate: 0.1,
                }),
                policy_crc: None,
            }),
        };
        // `run` in `dir`, with every episode's rollout counts set to `rollouts`.
        let with_rollouts = |dir: &str, rollouts: Option<(f64, f64)>| Run {
            dir: PathBuf::from(dir),
            episodes: run
                .episodes
                .iter()
                .map(|e| Episode { rollouts, ..*e })
                .collect(),
            ..run.clone()
        };
        // An older run: no learner health, greedy evaluations or rollout counts logged.
        let unlogged = Run {
            end: None,
            greedy: Vec::new(),
            held_out: None,
            ..with_rollouts("runs/la-d7-s2", None)
        };
        let idle = with_rollouts("runs/la-d7-s3", Some((0.0, 0.0)));
        let t = runs_table(&[run, unlogged, idle], 2);
        let rows: Vec<&str> = t.lines().skip(2).collect();
        // The last two episodes: 8 + 12 imagined in 2 + 3 rollouts, one of each at D_max.
        assert_eq!(
            rows,
            [
                "| la-d7-s1 | 0.000 | 0.000 | 50% | 50% | 5.0 | 0.500 | 2.00 | 4.00, 40% | 3 | 5 | 1.23e-2 | 697.250 | 62% (+3.50) | 40% (+2.25), 35% | 30%, 20%, 10% |",
                "| la-d7-s2 | 0.000 | 0.000 | 50% | 50% | 5.0 | 0.500 | 2.00 | — | 3 | — | — | — | — | — | — |",
                "| la-d7-s3 | 0.000 | 0.000 | 50% | 50% | 5.0 | 0.500 | 2.00 | no rollouts | 3 | 5 | 1.23e-2 | 697.250 | 62% (+3.50) | 40% (+2.25), 35% | 30%, 20%, 10% |",
            ]
        );
    }

    /// `eval.csv` rows by column name (an absent file: none; a bad field: an error naming the
    /// file and line), and Table I's greedy figures: each seed's last evaluation, averaged.
    #[test]
    fn greedy_evaluations_are_read_and_averaged_over_seeds() {
        let dir = std::env::temp_dir().join(format!("lagrasp-report-eval-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("eval.csv");
        std::fs::write(
            &path,
            "episodes,env_steps,success_rate,topple_rate,mean_return,mean_steps\n\
             100,900,0.2,0.5,-3,4.5\n200,1800,0.6,0.4,2,3.1\n",
        )
        .unwrap();
        let g = read_greedy(&path).unwrap();
        assert_eq!(g.len(), 2);
        assert_eq!(
            g[1],
            Greedy {
                episodes: 200.0,
                success_rate: 0.6,
                mean_return: 2.0
            }
        );
        assert!(read_greedy(&dir.join("absent.csv")).unwrap().is_empty());
        std::fs::write(&path, "episodes,success_rate,mean_return\n100,x,1\n").unwrap();
        let e = format!("{:#}", read_greedy(&path).unwrap_err());
        assert!(e.contains("eval.csv line 2"), "{e}");

        let run = |seed, greedy: Vec<Greedy>| Run {
            dir: PathBuf::from(format!("runs/none-d7-s{seed}")),
            cfg: TrainConfig::default(),
            returns: vec![0.0; 4],
            episodes: vec![Episode::default(); 4],
            end: None,
            greedy,
            held_out: None,
        };
        let (a, b) = (run(1, g.clone()), run(2, vec![g[0]]));
        let s = scores(&[&a, &b], 2);
        let ((sm, ss), (rm, _)) = s.greedy.unwrap();
        // Last evaluations: 60% (+2) and 20% (−3).
        assert!(
            (sm - 40.0).abs() < 1e-9 && (ss - 800f64.sqrt()).abs() < 1e-9,
            "{sm} {ss}"
        );
        assert!((rm + 0.5).abs() < 1e-12);
        let unlogged = run(3, Vec::new());
        assert!(scores(&[&a, &unlogged], 2).greedy.is_none());
        // The curve: only the marks both seeds evaluated at (100: 20% in both).
        let c = greedy_curve("x", &[&a, &b]).unwrap();
        assert_eq!((c.x, c.mean, c.std), (vec![100.0], vec![20.0], vec![0.0]));
        assert!(greedy_curve("x", &[&a, &unlogged]).is_none());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// The learner's end comes from the last row of `losses.csv` (its first rows may have empty
    /// fields); a file without the columns gives `None`.
    #[test]
    fn learner_end_reads_the_last_losses_row() {
        let dir = std::env::temp_dir().join(format!("lagrasp-report-end-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("losses.csv");
        std::fs::write(
            &path,
            "env_steps,rec_loss,latent_critic_loss,latent_live,latent_cv\n8,,0.5,0.5,0.02\n16,3.0,7.5,0.25,1e-9\n",
        )
        .unwrap();
        assert_eq!(
            read_learner_end(&path),
            Some(LearnerEnd {
                latent_cv: 1e-9,
                latent_critic_loss: 7.5,
                latent_live: 0.25,
            })
        );
        std::fs::write(&path, "env_steps,rec_loss\n8,1.0\n").unwrap();
        assert_eq!(read_learner_end(&path), None);
        assert_eq!(read_learner_end(&dir.join("absent.csv")), None);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

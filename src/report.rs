//! `lagrasp report`: Table I, Fig. 4 and Fig. 5 from the metrics of finished runs.
//!
//! It reads every run directory under the given folders (a run is a folder with `config.toml`,
//! `metrics.csv` and the `done.json` of [`crate::reproduce`]), groups the runs by (variant,
//! D_max), and writes:
//! - `table1.md`: learning speed (mean extrinsic return per episode over all episodes) and
//!   convergence (mean over the last `window` episodes), mean ± std over seeds, beside the
//!   paper's Table I;
//! - `fig4.png`: the moving-average return of each Table I variant, mean over seeds ±1 std;
//! - `fig5.png`: the same for LA-imagination at each D_max, with Deep ICAC for reference.
//!
//! Runs made on other machines merge: pass all their folders.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use crate::config::TrainConfig;
use crate::imagination::ImaginationKind;
use crate::reproduce::{Preset, DONE_FILE};

/// The paper's Table I (10K episodes, 5 seeds): (learning speed, convergence) of Deep ICAC,
/// + static imagination, + LA-imagination.
pub const PAPER_TABLE1: [(ImaginationKind, f64, f64); 3] = [
    (ImaginationKind::None, -2.039, 5.4),
    (ImaginationKind::Static, -0.548, 8.3),
    (ImaginationKind::La, 5.571, 9.4),
];

/// One finished run: its config and its returns in episode order.
#[derive(Clone, Debug)]
pub struct Run {
    pub dir: PathBuf,
    pub cfg: TrainConfig,
    pub returns: Vec<f64>,
}

/// Reads the finished runs under each of `dirs` (the folders themselves, their `runs/`
/// subfolder, or their direct subfolders).
pub fn load_runs(dirs: &[PathBuf]) -> Result<Vec<Run>> {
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
        let returns = read_returns(&metrics)?;
        anyhow::ensure!(
            returns.len() == cfg.episodes,
            "{} has {} episodes, but its run finished with `episodes` = {} in config.toml",
            metrics.display(),
            returns.len(),
            cfg.episodes
        );
        runs.push(Run { dir, cfg, returns });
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

/// ext_return of each row of a `metrics.csv`, in episode order.
fn read_returns(path: &Path) -> Result<Vec<f64>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .with_context(|| format!("{} has no `{name}` column", path.display()))
    };
    let (ep, ret) = (col("episode")?, col("ext_return")?);
    let mut rows = Vec::new();
    for (i, line) in lines.enumerate() {
        let f: Vec<&str> = line.split(',').collect();
        let parse = |c: usize| -> Result<f64> {
            f.get(c)
                .and_then(|v| v.parse().ok())
                .with_context(|| format!("{} line {}: bad field {}", path.display(), i + 2, c + 1))
        };
        rows.push((parse(ep)? as u64, parse(ret)?));
    }
    rows.sort_by_key(|r| r.0);
    Ok(rows.into_iter().map(|r| r.1).collect())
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
    Scores {
        seeds: runs.len(),
        episodes,
        speed: mean_std(&speed),
        convergence: mean_std(&conv),
    }
}

/// Table I as markdown: ours (mean ± std over seeds) beside the paper's.
pub fn table1(runs: &[Run], d_max: usize, window: usize) -> String {
    let g = group(runs);
    let mut cols = Vec::new();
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
    t
}

/// One curve of a figure: mean and std over seeds of the smoothed returns.
pub struct Curve {
    pub label: String,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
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
        label: match runs.len() {
            1 => format!("{label} (1 seed)"),
            n => format!("{label} ({n} seeds)"),
        },
        mean,
        std,
    }
}

/// Writes `table1.md`, `fig4.png` and `fig5.png` into `out` from the finished runs under `dirs`.
/// The D_max of Table I, the smoothing and the convergence window come from the first
/// `preset.toml` found in `out`, then in `dirs` (what `reproduce` saved), else from the paper
/// preset (said on stderr).
pub fn report(dirs: &[PathBuf], out: &Path) -> Result<ReportSummary> {
    let found = std::iter::once(out)
        .chain(dirs.iter().map(PathBuf::as_path))
        .map(|d| d.join("preset.toml"))
        .find(|p| p.exists());
    let preset: Preset = match found {
        Some(p) => {
            let text = std::fs::read_to_string(&p)
                .with_context(|| format!("cannot read {}", p.display()))?;
            toml::from_str(&text).with_context(|| format!("invalid {}", p.display()))?
        }
        None => {
            eprintln!(
                "report: no preset.toml in the folders; smoothing and D_max of the paper preset"
            );
            Preset::paper()
        }
    };
    let runs = load_runs(dirs)?;
    anyhow::ensure!(
        !runs.is_empty(),
        "no finished runs (folders with {DONE_FILE}) under {}",
        dirs.iter()
            .map(|d| d.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let table = table1(&runs, preset.d_max, preset.convergence_window);
    crate::checkpoint::write_atomic(out.join("table1.md"), table.as_bytes())?;

    let g = group(&runs);
    let label = |v: &str| match v {
        "none" => "Deep ICAC".to_string(),
        "static" => "+ static imagination".to_string(),
        _ => "+ LA-imagination".to_string(),
    };
    let none_key = g.keys().find(|k| k.0 == "none").cloned();
    let mut fig4 = Vec::new();
    for v in ["none", "static", "la"] {
        let key = if v == "none" {
            none_key.clone()
        } else {
            Some((v.to_string(), preset.d_max))
        };
        if let Some(r) = key.and_then(|k| g.get(&k)) {
            fig4.push(curve(&label(v), r, preset.smoothing));
        }
    }
    let mut fig5 = Vec::new();
    if let Some(r) = none_key.as_ref().and_then(|k| g.get(k)) {
        fig5.push(curve("Deep ICAC", r, preset.smoothing));
    }
    for ((v, d), r) in &g {
        if v == "la" {
            fig5.push(curve(&format!("LA, D_max = {d}"), r, preset.smoothing));
        }
    }
    let title4 = format!(
        "Fig. 4: episode return, {}-episode moving average, mean ± 1 std",
        preset.smoothing
    );
    crate::plot::curves(&out.join("fig4.png"), &title4, &fig4)?;
    let title5 = format!(
        "Fig. 5: LA-imagination by D_max, {}-episode moving average",
        preset.smoothing
    );
    crate::plot::curves(&out.join("fig5.png"), &title5, &fig5)?;
    Ok(ReportSummary {
        runs: runs.len(),
        table,
    })
}

/// What `report` wrote.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ReportSummary {
    pub runs: usize,
    pub table: String,
}

#[cfg(test)]
mod tests {
    use super::*;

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
}

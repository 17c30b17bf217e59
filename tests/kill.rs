//! A run survives SIGKILL at any instant: a real `lagrasp train` process killed at seeded
//! random moments, at least 20 times, and resumed each time, ends with the same files as a run
//! never killed (issue 19). Takes a few minutes; not a timing claim.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};

/// The binary under test: this build's, or `LAGRASP_BIN` (to run the test against another build).
fn bin() -> String {
    std::env::var("LAGRASP_BIN").unwrap_or_else(|_| env!("CARGO_BIN_EXE_lagrasp").to_string())
}

/// Small and quick, with a checkpoint every episode and a greedy evaluation every 3, so kills
/// land in every phase: start-up, stepping, CSV writes, evaluations and checkpoint writes.
const CONFIG: &str = r#"
seed = 7
envs = 2
episodes = 30
batch = 8
pixel_buffer = 200
latent_buffer = 600
ae_updates_per_transition = 0.2
latent_updates_per_transition = 1.0
learning_starts = 8
checkpoint_every = 1
eval_every = 3
eval_episodes = 2
threads = 1

[world_model]
train_steps = 2
"#;

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lagrasp-kill-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn train(args: &[&str]) -> Command {
    let mut c = Command::new(bin());
    c.arg("train")
        .args(args)
        .args(["--device", "cpu", "--json"])
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    c
}

/// The command that starts or continues the run in `out`: `--resume` once it has a config.
fn next(out: &Path, config: &Path) -> Command {
    if out.join("config.toml").exists() {
        train(&["--resume", out.to_str().unwrap()])
    } else {
        train(&[
            "--config",
            config.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
    }
}

/// A CSV's rows with the `wall_s` column (wall-clock time) removed.
fn rows(path: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(path).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let wall = header.iter().position(|h| *h == "wall_s");
    text.lines()
        .map(|l| {
            l.split(',')
                .enumerate()
                .filter(|(i, _)| Some(*i) != wall)
                .map(|(_, f)| f)
                .collect::<Vec<_>>()
                .join(",")
        })
        .collect()
}

#[test]
fn a_run_killed_twenty_times_at_random_moments_ends_like_one_never_killed() {
    let config = dir("config").with_extension("toml");
    std::fs::write(&config, CONFIG).unwrap();

    // The reference run, timed: the whole of it, and its start-up (until its first checkpoint,
    // at the end of its first episode).
    let reference = dir("reference");
    let t0 = Instant::now();
    let mut child = next(&reference, &config).spawn().unwrap();
    let mut startup = None;
    while child.try_wait().unwrap().is_none() {
        if startup.is_none() && reference.join("checkpoint.bin").exists() {
            startup = Some(t0.elapsed().as_secs_f64());
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let full = t0.elapsed().as_secs_f64();
    let startup = startup.expect("the reference run wrote no checkpoint");

    let killed = dir("killed");
    let mut rng = rand_pcg::Pcg64::seed_from_u64(19);
    let (mut kills, mut starts) = (0, 0);
    let mut progress = Vec::new();
    while kills < 20 {
        starts += 1;
        assert!(
            starts < 200,
            "{kills} kills in {starts} starts: the run makes no progress"
        );
        let mut child = next(&killed, &config)
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        // Anywhere in start-up, steps, CSV writes, evaluations or checkpoint writes: within the
        // start-up and a sixteenth of the rest of a run, so that twenty kills mostly leave the
        // run unfinished (a segment runs at most a sixteenth past start-up).
        let window = startup + (full - startup) / 16.0;
        let after = Duration::from_secs_f64(rng.random_range(0.0..window));
        let t = Instant::now();
        while t.elapsed() < after && child.try_wait().unwrap().is_none() {
            std::thread::sleep(Duration::from_millis(2));
        }
        if let Some(status) = child.try_wait().unwrap() {
            // It finished (or failed) first: a kill must still follow, so start it all again.
            assert!(status.success(), "a resumed run failed with {status}");
            std::fs::remove_dir_all(&killed).unwrap();
            kills = 0;
            progress.clear();
            continue;
        }
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        kills += 1;
        // Where the kill left the run: the checkpoint's episodes, read from the logged rows.
        let logged = std::fs::read_to_string(killed.join("metrics.csv"))
            .map(|t| t.lines().count().saturating_sub(1))
            .unwrap_or(0);
        progress.push(logged);
    }
    eprintln!(
        "reference run {full:.1} s, its first checkpoint at {startup:.1} s; {kills} kills in {starts} starts; metrics.csv rows at each \
         kill: {progress:?}"
    );
    // The kills landed in the run, not all in start-up: rows were logged, and later kills
    // found more of them than earlier ones.
    assert!(
        progress.iter().any(|&r| r > 0) && progress.last() > progress.first(),
        "{progress:?}"
    );
    let out = next(&killed, &config).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in ["metrics.csv", "losses.csv", "eval.csv", "config.toml"] {
        assert_eq!(
            rows(&killed.join(f)),
            rows(&reference.join(f)),
            "{f} differs"
        );
    }
}

//! `lagrasp reproduce --preset smoke` end to end: the runs, the table and both figures; a second
//! call redoes nothing; an interrupted run resumes; the scene is kept with the runs; `report`
//! rebuilds the same table.

use std::path::Path;
use std::process::Command;

fn run(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_lagrasp"))
        .args(args)
        .env("LAGRASP_DEVICE", "cpu")
        .output()
        .unwrap()
}

/// `lagrasp ARGS`, which must succeed: its stdout.
fn lagrasp(args: &[&str]) -> String {
    let out = run(args);
    assert!(
        out.status.success(),
        "lagrasp {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// `lagrasp ARGS`, which must fail: its stderr.
fn lagrasp_fails(args: &[&str]) -> String {
    let out = run(args);
    assert!(!out.status.success(), "lagrasp {args:?} succeeded");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// `lagrasp reproduce --preset smoke --out DIR --json`, its summary.
fn reproduce_smoke(dir: &str) -> serde_json::Value {
    serde_json::from_str(&lagrasp(&[
        "reproduce",
        "--preset",
        "smoke",
        "--out",
        dir,
        "--json",
    ]))
    .unwrap()
}

fn png_size(p: &Path) -> (u32, u32) {
    let img = image::open(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    (img.width(), img.height())
}

#[test]
fn reproduce_smoke_writes_table_and_figures_and_report_rebuilds_them() {
    let dir = std::env::temp_dir().join(format!("lagrasp-smoke-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let d = dir.to_str().unwrap();
    let first = reproduce_smoke(d);
    // 3 variants × 2 seeds + LA at D_max 1 × 2 seeds.
    assert_eq!(first["runs"], 8);
    assert_eq!(first["started"], 8);
    let table = std::fs::read_to_string(dir.join("table1.md")).unwrap();
    // The smoke preset evaluates the mean action every 2 episodes: Table I has its row.
    for want in [
        "Deep ICAC",
        "+ LA-imagination",
        "-2.039",
        "5.571",
        "2 × 4",
        "mean action at the end",
    ] {
        assert!(table.contains(want), "table1.md lacks {want}:\n{table}");
    }
    assert!(png_size(&dir.join("fig4.png")).0 > 100);
    assert!(png_size(&dir.join("fig5.png")).0 > 100);
    assert!(png_size(&dir.join(lagrasp::report::GREEDY_FIGURE)).0 > 100);
    // runs.md: a header, its rule, and one row per run.
    let per_run = std::fs::read_to_string(dir.join("runs.md")).unwrap();
    assert_eq!(per_run.lines().count(), 2 + 8, "{per_run}");
    assert!(per_run.contains("| la-d1-s2 |"), "{per_run}");
    for run in ["none-d7-s1", "la-d1-s2"] {
        let m = std::fs::read_to_string(dir.join("runs").join(run).join("metrics.csv")).unwrap();
        assert_eq!(m.lines().count(), 1 + 4, "{run}: 4 episodes");
        let e = std::fs::read_to_string(dir.join("runs").join(run).join("eval.csv")).unwrap();
        assert!(e.lines().count() >= 2, "{run}: no greedy evaluation\n{e}");
        // The held-out evaluation of the final mean action (4 episodes in the smoke preset).
        let h = std::fs::read_to_string(dir.join("runs").join(run).join("held_out.json")).unwrap();
        let h: serde_json::Value = serde_json::from_str(&h).unwrap();
        assert_eq!(h["episodes"], 4, "{h}");
        assert_eq!(h["seed"], lagrasp::report::HELD_OUT_SEED, "{h}");
        // A finished run keeps no lock file.
        assert!(!dir
            .join("runs")
            .join(run)
            .join(lagrasp::run_dir::LOCK_FILE)
            .exists());
        // The GIF of its final mean action: 64x32 frames at 4x inside a 3-pixel border, one
        // per step and the first observation.
        let gif = dir
            .join("runs")
            .join(run)
            .join(lagrasp::reproduce::EPISODE_GIF);
        assert_eq!(png_size(&gif), (4 * 64 + 6, 4 * 32 + 6));
        let frames = image::AnimationDecoder::into_frames(
            image::codecs::gif::GifDecoder::new(std::io::BufReader::new(
                std::fs::File::open(&gif).unwrap(),
            ))
            .unwrap(),
        )
        .count();
        assert!((2..=51).contains(&frames), "{run}: {frames} frames");
    }
    assert!(per_run.contains("held-out: success"), "{per_run}");
    // LA against Deep ICAC and static, paired over the 2 seeds.
    assert!(
        table.contains("| LA against |") && table.contains("| Deep ICAC | "),
        "{table}"
    );

    // Again: nothing is redone. With one run's done-marker gone it resumes that run only (from
    // its last checkpoint, which here is at its end; resuming mid-run is tests/train.rs's).
    let again = reproduce_smoke(d);
    assert_eq!(again["skipped"], 8);
    std::fs::remove_file(dir.join("runs/la-d7-s2/done.json")).unwrap();
    let resumed = reproduce_smoke(d);
    assert_eq!(
        (resumed["skipped"].clone(), resumed["resumed"].clone()),
        (7.into(), 1.into())
    );
    assert_eq!(
        std::fs::read_to_string(dir.join("table1.md")).unwrap(),
        table
    );

    // The runs' scene (the preset's: the author code's workspace) is saved beside them, and
    // another scene on the same folder is refused, naming the saved file.
    let saved = std::fs::read_to_string(dir.join("scene.toml")).unwrap();
    assert!(saved.contains("limits_deg = [-30.0, 30.0]"), "{saved}");
    let default_scene = concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/nico_grasp.toml");
    let err = lagrasp_fails(&[
        "reproduce",
        "--preset",
        "smoke",
        "--out",
        d,
        "--scene",
        default_scene,
    ]);
    assert!(
        err.contains("another scene") && err.contains("scene.toml"),
        "{err}"
    );

    // `report` elsewhere rebuilds the same table (reading the preset saved in the runs' folder).
    let other = dir.join("report");
    std::fs::create_dir_all(&other).unwrap();
    let printed = lagrasp(&[
        "report",
        d,
        "--out",
        other.to_str().unwrap(),
        "--held-out",
        "4",
    ]);
    assert_eq!(
        std::fs::read_to_string(other.join("table1.md")).unwrap(),
        table
    );
    assert_eq!(printed, table);
    assert!(png_size(&other.join("fig4.png")).0 > 100);

    // A folder without finished runs is a clear error.
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let err = lagrasp_fails(&["report", empty.to_str().unwrap()]);
    assert!(err.contains("no finished runs"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `lagrasp reproduce --preset smoke --jobs 1 --json` into `out` with extra arguments and
/// environment, started (not waited for).
fn spawn_smoke(out: &Path, args: &[&str], env: &[(&str, &str)]) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_lagrasp"))
        .args([
            "reproduce",
            "--preset",
            "smoke",
            "--jobs",
            "1",
            "--json",
            "--out",
        ])
        .arg(out)
        .args(args)
        .env("LAGRASP_DEVICE", "cpu")
        .envs(env.iter().copied())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap()
}

/// Waits for the shard processes: each succeeded; their summaries and stderr.
fn finish(children: Vec<std::process::Child>) -> Vec<(serde_json::Value, String)> {
    children
        .into_iter()
        .map(|c| {
            let out = c.wait_with_output().unwrap();
            let err = String::from_utf8_lossy(&out.stderr).into_owned();
            assert!(out.status.success(), "a shard failed:\n{err}");
            (serde_json::from_slice(&out.stdout).unwrap(), err)
        })
        .collect()
}

/// The smoke preset as 3 shard processes started side by side, into one shared folder (shard 0
/// by `--shard`, shards 1 and 2 as Slurm array tasks would be told) and into folders of their
/// own, gives after `report` the same table1.md and runs.md as one process running it whole; so
/// do two whole calls side by side on one folder.
#[test]
fn three_shards_side_by_side_give_the_same_tables_as_one_process() {
    let base = std::env::temp_dir().join(format!("lagrasp-shards-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    let (one, shared) = (base.join("one"), base.join("shared"));
    let whole = reproduce_smoke(one.to_str().unwrap());
    assert_eq!(whole["runs"], 8);

    let results = finish(vec![
        spawn_smoke(&shared, &["--shard", "0/3"], &[]),
        // An array --array=1-3: task 2 is the second of three.
        spawn_smoke(
            &shared,
            &[],
            &[
                ("SLURM_ARRAY_TASK_ID", "2"),
                ("SLURM_ARRAY_TASK_MIN", "1"),
                ("SLURM_ARRAY_TASK_MAX", "3"),
            ],
        ),
        spawn_smoke(
            &shared,
            &[],
            &[
                ("SLURM_ARRAY_TASK_ID", "2"),
                ("SLURM_ARRAY_TASK_COUNT", "3"),
            ],
        ),
    ]);
    // Round robin over the 8 runs: 3, 3 and 2.
    let counts: Vec<u64> = results
        .iter()
        .map(|r| r.0["runs"].as_u64().unwrap())
        .collect();
    assert_eq!(counts, [3, 3, 2]);
    assert!(results[1].1.contains("shard 1 of 3"), "{}", results[1].1);
    assert!(results[2].1.contains("shard 2 of 3"), "{}", results[2].1);
    assert!(
        !shared.join("table1.md").exists(),
        "a shard wrote the report"
    );
    // As scripts/slurm/report.sbatch calls it: the held-out count is the preset's.
    lagrasp(&["report", shared.to_str().unwrap()]);

    let own: Vec<_> = (0..3).map(|i| base.join(format!("own-{i}"))).collect();
    finish(
        own.iter()
            .enumerate()
            .map(|(i, d)| spawn_smoke(d, &["--shard", &format!("{i}/3")], &[]))
            .collect(),
    );
    let merged = base.join("merged");
    let mut args = vec!["report".to_string()];
    args.extend(own.iter().map(|d| d.to_str().unwrap().to_string()));
    args.extend(["--out", merged.to_str().unwrap(), "--held-out", "4"].map(String::from));
    lagrasp(&args.iter().map(String::as_str).collect::<Vec<_>>());

    for f in ["table1.md", "runs.md"] {
        let want = std::fs::read_to_string(one.join(f)).unwrap();
        assert_eq!(
            std::fs::read_to_string(shared.join(f)).unwrap(),
            want,
            "{f}, one folder"
        );
        assert_eq!(
            std::fs::read_to_string(merged.join(f)).unwrap(),
            want,
            "{f}, merged"
        );
    }

    // Every run's held-out evaluation is the one process's (the smoke preset's 4 episodes).
    for run in std::fs::read_dir(one.join("runs")).unwrap() {
        let name = run.unwrap().file_name();
        let path = |d: &std::path::Path| d.join("runs").join(&name).join("held_out.json");
        let want = std::fs::read_to_string(path(&one)).unwrap();
        assert!(want.contains("\"episodes\": 4"), "{want}");
        assert_eq!(
            std::fs::read_to_string(path(&shared)).unwrap(),
            want,
            "{name:?}: held_out.json"
        );
    }

    // A second call of a shard redoes nothing; the plan shows every run done, in its shard.
    let again = finish(vec![spawn_smoke(&shared, &["--shard", "1/3"], &[])]);
    assert_eq!(again[0].0["skipped"], 3);
    let plan = lagrasp(&[
        "reproduce",
        "--preset",
        "smoke",
        "--out",
        shared.to_str().unwrap(),
        "--plan",
        "3",
    ]);
    assert_eq!(plan.matches(" done ").count(), 8, "{plan}");
    assert!(
        plan.contains("la-d1-s2") && plan.contains("shard 2:"),
        "{plan}"
    );

    // Two whole `reproduce` calls side by side on one folder share its runs: a run the other
    // process holds is left to it, every run is trained once, and the tables are one process's.
    let two = base.join("two");
    let pair = finish(vec![
        spawn_smoke(&two, &[], &[]),
        spawn_smoke(&two, &[], &[]),
    ]);
    let started: u64 = pair.iter().map(|r| r.0["started"].as_u64().unwrap()).sum();
    assert_eq!(started, 8, "{pair:?}");
    for (summary, err) in &pair {
        let busy = summary["busy"].as_u64().unwrap();
        assert_eq!(err.matches("left to it").count() as u64, busy, "{err}");
    }
    // The call that finished last wrote the report.
    for f in ["table1.md", "runs.md"] {
        assert_eq!(
            std::fs::read_to_string(two.join(f)).unwrap(),
            std::fs::read_to_string(one.join(f)).unwrap(),
            "{f}, two processes on one folder"
        );
    }
    let _ = std::fs::remove_dir_all(&base);
}

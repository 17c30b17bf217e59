//! Bad input on the command line ends in a clear error, at once, never a panic or a machine
//! that allocates until it gives out (issue 19).

use std::process::Command;

/// Runs lagrasp capped at 2 GiB (`LAGRASP_MEMORY_LIMIT`), so what is refused does not depend
/// on the machine's memory.
fn lagrasp(args: &[&str]) -> (i32, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_lagrasp"))
        .env("LAGRASP_MEMORY_LIMIT", "2G")
        .args(args)
        .output()
        .unwrap();
    let code = out.status.code().unwrap_or(-1);
    (code, String::from_utf8_lossy(&out.stderr).into_owned())
}

/// An error exit (1, anyhow's), not a panic (101) or a signal.
fn refused(args: &[&str], says: &[&str]) {
    let (code, err) = lagrasp(args);
    assert_eq!(code, 1, "{args:?}: exit {code}: {err}");
    for s in says {
        assert!(err.contains(s), "{args:?}: {err}");
    }
}

#[test]
fn huge_environment_counts_are_refused_with_the_memory_they_need() {
    let dir = std::env::temp_dir().join(format!("lagrasp-cli-envs-{}", std::process::id()));
    let out = dir.to_str().unwrap();
    std::fs::create_dir_all(&dir).unwrap();
    let pixel = dir.join("pixel.toml");
    std::fs::write(&pixel, "pixel_buffer = 5000000\n").unwrap();
    refused(
        &[
            "train", "--envs", "5000000", "--device", "cpu", "--out", out,
        ],
        &["`envs` = 5000000", "GiB"],
    );
    // Within the range, but more than the cap (100 K worlds ≈ 13 GiB).
    refused(
        &[
            "bench",
            "physics",
            "--envs",
            "100000",
            "--threads",
            "1",
            "--seconds",
            "0.1",
        ],
        &["100000 environments", "GiB", "LAGRASP_MEMORY_LIMIT allows"],
    );
    refused(
        &["eval", "--envs", "100000", "--episodes", "100000"],
        &["GiB", "LAGRASP_MEMORY_LIMIT allows"],
    );
    // A replay buffer too large for the cap (5M frame pairs ≈ 57 GiB).
    refused(
        &[
            "train",
            "--config",
            pixel.to_str().unwrap(),
            "--device",
            "cpu",
            "--out",
            out,
        ],
        &["`pixel_buffer` = 5000000", "LAGRASP_MEMORY_LIMIT allows"],
    );
    assert!(
        !dir.join("metrics.csv").exists(),
        "a refused run wrote files"
    );
}

#[test]
fn empty_evaluations_are_refused() {
    refused(&["eval", "--episodes", "0"], &["--episodes"]);
    refused(&["eval", "--envs", "0"], &["--envs"]);
}

#[test]
fn bad_config_values_are_refused_naming_file_and_field() {
    let dir = std::env::temp_dir().join(format!("lagrasp-cli-config-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("bad.toml");
    std::fs::write(&cfg, "[cacla]\nactor_out_init = nan\n").unwrap();
    let out = dir.join("run");
    refused(
        &[
            "train",
            "--config",
            cfg.to_str().unwrap(),
            "--device",
            "cpu",
            "--out",
            out.to_str().unwrap(),
        ],
        &["`cacla.actor_out_init`", cfg.to_str().unwrap()],
    );
    refused(
        &["train", "--resume", dir.join("nothing").to_str().unwrap()],
        &["config.toml"],
    );
}

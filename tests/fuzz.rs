//! No input makes lagrasp panic (issue 19): seeded mutations of valid scene files, config
//! files and checkpoints (bit flips, truncations, deleted and duplicated lines, extreme numbers,
//! payload bytes behind a recomputed CRC) go through the real loaders, and each one ends in a
//! valid value or an error, never a panic. Stable Rust: a plain seeded loop, no fuzzer.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

use lagrasp::config::TrainConfig;
use lagrasp::gpu::ComputeDevice;
use lagrasp::scene::SceneSpec;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// The seed of each test's mutations: `base` plus `LAGRASP_FUZZ_SEED` (default 0), so more
/// seeds can be tried without editing the test (`LAGRASP_FUZZ_SEED=7 cargo test --release
/// --test fuzz`).
fn seed(base: u64) -> Pcg64 {
    let extra = std::env::var("LAGRASP_FUZZ_SEED")
        .ok()
        .and_then(|s| s.parse::<u64>().ok())
        .unwrap_or(0);
    Pcg64::seed_from_u64(base.wrapping_add(extra.wrapping_mul(1000)))
}

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lagrasp-fuzz-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Numbers a careless or hostile file may hold.
const EXTREMES: [&str; 16] = [
    "nan",
    "inf",
    "-inf",
    "1e39",
    "-1e39",
    "1e308",
    "-1e308",
    "0",
    "-0.0",
    "-1",
    "1e-45",
    "18446744073709551615",
    "9223372036854775807",
    "-9223372036854775808",
    "4294967296",
    "\"x\"",
];

/// One mutation of the TOML `text`.
fn mutate_toml(text: &str, rng: &mut Pcg64) -> Vec<u8> {
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    match rng.random_range(0..6) {
        0 => {
            let mut b = text.as_bytes().to_vec();
            let i = rng.random_range(0..b.len());
            b[i] ^= 1 << rng.random_range(0..8);
            return b;
        }
        1 => {
            let n = rng.random_range(0..text.len());
            return text.as_bytes()[..n].to_vec();
        }
        2 => {
            let i = rng.random_range(0..lines.len());
            lines.remove(i);
        }
        3 => {
            let i = rng.random_range(0..lines.len());
            let l = lines[i].clone();
            lines.insert(i, l);
        }
        _ => {
            // A number (or an array's number) on a `key = value` line becomes an extreme.
            let with_value: Vec<usize> = (0..lines.len())
                .filter(|&i| lines[i].contains('=') && !lines[i].trim_start().starts_with('#'))
                .collect();
            let i = with_value[rng.random_range(0..with_value.len())];
            let (key, value) = lines[i].split_once('=').unwrap();
            let x = EXTREMES[rng.random_range(0..EXTREMES.len())];
            let value = if value.trim_start().starts_with('[') {
                let parts: Vec<&str> = value.trim().trim_matches(['[', ']']).split(',').collect();
                let k = rng.random_range(0..parts.len());
                let parts: Vec<&str> = parts
                    .iter()
                    .enumerate()
                    .map(|(j, p)| if j == k { x } else { p.trim() })
                    .collect();
                format!("[{}]", parts.join(", "))
            } else {
                x.to_string()
            };
            lines[i] = format!("{key}= {value}");
        }
    }
    let mut s = lines.join("\n");
    s.push('\n');
    s.into_bytes()
}

/// What a mutation loop saw: mutants that loaded, and mutants refused with an error that names
/// their file (checked as each is counted).
#[derive(Default)]
struct Tally {
    accepted: usize,
    refused: usize,
}

impl Tally {
    fn refused(&mut self, file: &Path, e: anyhow::Error) {
        self.refused += 1;
        let e = format!("{e:#}");
        assert!(e.contains(&file.display().to_string()), "unnamed file: {e}");
    }

    /// Prints the counts, and asserts each reached its minimum (the mutations reach both paths).
    fn done(&self, accepted: usize, refused: usize) {
        let (a, r) = (self.accepted, self.refused);
        eprintln!("{a} accepted, {r} refused");
        assert!(a > accepted && r > refused, "{a} accepted, {r} refused");
    }
}

/// `f` must return, not panic; the panic's message and the input's file otherwise.
fn no_panic<T>(what: &Path, f: impl FnOnce() -> T) -> T {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(v) => v,
        Err(e) => {
            let msg = e
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            panic!("{} made a loader panic: {msg}", what.display());
        }
    }
}

#[test]
fn mutated_scene_files_load_as_valid_scenes_or_errors() {
    let d = dir("scene");
    let mut rng = seed(19);
    let mut tally = Tally::default();
    for name in lagrasp::scene::EMBEDDED_SCENES.iter().map(|s| s.0) {
        let text = SceneSpec::embedded_toml(name).unwrap();
        for k in 0..700 {
            let p = d.join(format!("{name}-{k}.toml"));
            std::fs::write(&p, mutate_toml(text, &mut rng)).unwrap();
            match no_panic(&p, || SceneSpec::load(&p)) {
                Ok(scene) => {
                    tally.accepted += 1;
                    scene.validate().unwrap();
                    // An accepted scene builds a world that steps and renders.
                    no_panic(&p, || {
                        let mut env = lagrasp::sim::VecEnv::new(&scene, 1, k, 1).unwrap();
                        let mut out = Vec::new();
                        for a in [[1.0, -1.0], [-1.0, -1.0], [0.3, 1.0]] {
                            env.step(&[a], &mut out);
                        }
                        let mut r =
                            lagrasp::render::Renderer::new(&ComputeDevice::Cpu, &scene).unwrap();
                        let mut frames = Vec::new();
                        env.render(&mut r, &mut frames).unwrap();
                    });
                }
                Err(e) => tally.refused(&p, e),
            }
        }
    }
    tally.done(100, 100);
}

#[test]
fn mutated_config_files_load_as_valid_configs_or_errors() {
    let d = dir("config");
    let text = TrainConfig::default().to_toml().unwrap();
    let mut rng = seed(20);
    let mut tally = Tally::default();
    for k in 0..3000 {
        let p = d.join(format!("config-{k}.toml"));
        std::fs::write(&p, mutate_toml(&text, &mut rng)).unwrap();
        match no_panic(&p, || TrainConfig::load(&p)) {
            Ok(cfg) => {
                tally.accepted += 1;
                cfg.validate().unwrap();
            }
            Err(e) => tally.refused(&p, e),
        }
    }
    tally.done(100, 100);
}

/// `bytes` (a checkpoint container) with its payload changed by one seeded mutation, and the
/// header's length and CRC made to match, so the decoder and the checks behind it see it.
fn mutate_payload(bytes: &[u8], rng: &mut Pcg64) -> Vec<u8> {
    const HEADER: usize = lagrasp::checkpoint::HEADER_LEN;
    let mut payload = bytes[HEADER..].to_vec();
    let n = payload.len();
    // Where: the start (the config, the worlds), the end (RNGs, per-environment totals,
    // counters), or anywhere.
    let at = match rng.random_range(0..3) {
        0 => rng.random_range(0..n.min(8192)),
        1 => rng.random_range(n.saturating_sub(65536)..n),
        _ => rng.random_range(0..n),
    };
    match rng.random_range(0..4) {
        0 => payload[at] ^= 1 << rng.random_range(0..8),
        1 => payload.truncate(at),
        _ => {
            let v: [u8; 8] = match rng.random_range(0..6) {
                0 => u64::MAX.to_le_bytes(),
                1 => (1u64 << 40).to_le_bytes(),
                2 => f64::NAN.to_le_bytes(),
                3 => f64::INFINITY.to_le_bytes(),
                4 => [0xff, 0xff, 0xc0, 0x7f, 0xff, 0xff, 0xc0, 0x7f], // two f32 NaNs
                _ => [0; 8],
            };
            let end = (at + 8).min(n);
            payload[at..end].copy_from_slice(&v[..end - at]);
        }
    }
    let mut out = bytes[..HEADER].to_vec();
    out[28..36].copy_from_slice(&(payload.len() as u64).to_le_bytes());
    out[36..40].copy_from_slice(&crc32fast::hash(&payload).to_le_bytes());
    out.extend_from_slice(&payload);
    out
}

#[test]
fn mutated_checkpoints_resume_as_valid_runs_or_errors() {
    use lagrasp::run_dir::{CHECKPOINT_FILE, POLICY_FILE};
    use lagrasp::train::Trainer;
    let run = dir("ckpt-run");
    let cfg = TrainConfig {
        seed: 5,
        envs: 2,
        episodes: 2,
        batch: 4,
        pixel_buffer: 8,
        latent_buffer: 16,
        ae_updates_per_transition: 0.05,
        latent_updates_per_transition: 0.2,
        learning_starts: 4,
        checkpoint_every: 1,
        eval_every: 0,
        threads: 1,
        ..Default::default()
    };
    let scene = SceneSpec::default_scene();
    lagrasp::train::run(cfg, &scene, &ComputeDevice::Cpu, &run, &Default::default()).unwrap();
    let good = std::fs::read(run.join(CHECKPOINT_FILE)).unwrap();
    let policy = std::fs::read(run.join(POLICY_FILE)).unwrap();

    let d = dir("ckpt");
    let p = d.join(CHECKPOINT_FILE);
    let mut rng = seed(21);
    let mut tally = Tally::default();
    for _ in 0..400 {
        std::fs::write(&p, mutate_payload(&good, &mut rng)).unwrap();
        match no_panic(&p, || {
            Trainer::resume(&p, &scene, &ComputeDevice::Cpu, Some(4))
        }) {
            Ok(mut t) => {
                tally.accepted += 1;
                // What was accepted also trains (or stops with an error, e.g. a NaN weight).
                no_panic(&p, || {
                    for _ in 0..3 {
                        if t.step().is_err() {
                            break;
                        }
                    }
                });
            }
            Err(e) => tally.refused(&p, e),
        }
    }
    tally.done(10, 50);

    let p = d.join(POLICY_FILE);
    for _ in 0..300 {
        std::fs::write(&p, mutate_payload(&policy, &mut rng)).unwrap();
        if let Err(e) = no_panic(&p, || {
            lagrasp::run_dir::load_policy(&d, &ComputeDevice::Cpu)
        }) {
            Tally::default().refused(&p, e);
        }
    }
}

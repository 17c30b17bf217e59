//! TensorBoard event files (`DIR/tb/`): decoded here with a reader of their own (a bitwise
//! CRC-32C and a protobuf wire-format parser by the field numbers of TensorFlow's event.proto,
//! nothing of `lagrasp::tensorboard`), and checked against the run's CSVs.

use lagrasp::config::TrainConfig;
use lagrasp::gpu::ComputeDevice;
use lagrasp::scene::SceneSpec;
use lagrasp::train::RunOptions;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), bit by bit.
fn crc32c(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= b as u32;
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0x82F6_3B78
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

fn masked(bytes: &[u8]) -> u32 {
    let c = crc32c(bytes);
    c.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn varint(b: &[u8], at: &mut usize) -> u64 {
    let (mut v, mut shift) = (0u64, 0);
    loop {
        let byte = b[*at];
        *at += 1;
        v |= ((byte & 0x7f) as u64) << shift;
        if byte & 0x80 == 0 {
            return v;
        }
        shift += 7;
    }
}

/// The fields of one protobuf message: (field number, wire type, bytes or value).
#[derive(Debug)]
enum Field {
    Varint(u64),
    Fixed64([u8; 8]),
    Fixed32([u8; 4]),
    Bytes(Vec<u8>),
}

fn fields(b: &[u8]) -> Vec<(u64, Field)> {
    let mut at = 0;
    let mut out = Vec::new();
    while at < b.len() {
        let key = varint(b, &mut at);
        let (num, wire) = (key >> 3, key & 7);
        let f = match wire {
            0 => Field::Varint(varint(b, &mut at)),
            1 => {
                at += 8;
                Field::Fixed64(b[at - 8..at].try_into().unwrap())
            }
            2 => {
                let n = varint(b, &mut at) as usize;
                at += n;
                Field::Bytes(b[at - n..at].to_vec())
            }
            5 => {
                at += 4;
                Field::Fixed32(b[at - 4..at].try_into().unwrap())
            }
            w => panic!("wire type {w} in an Event"),
        };
        out.push((num, f));
    }
    out
}

/// One decoded `Event`.
#[derive(Debug, Default)]
struct Event {
    wall_time: f64,
    step: i64,
    file_version: Option<String>,
    /// (tag, simple_value) of its `Summary`.
    values: Vec<(String, f32)>,
}

/// Every record of an event file: both CRCs of each frame checked.
fn read_events(path: &Path) -> Vec<Event> {
    let b = std::fs::read(path).unwrap();
    let mut at = 0;
    let mut out = Vec::new();
    while at < b.len() {
        let len_bytes = &b[at..at + 8];
        let len = u64::from_le_bytes(len_bytes.try_into().unwrap()) as usize;
        let crc_len = u32::from_le_bytes(b[at + 8..at + 12].try_into().unwrap());
        assert_eq!(crc_len, masked(len_bytes), "length CRC at byte {at}");
        let payload = &b[at + 12..at + 12 + len];
        let crc = u32::from_le_bytes(b[at + 12 + len..at + 16 + len].try_into().unwrap());
        assert_eq!(crc, masked(payload), "payload CRC at byte {at}");
        at += 16 + len;
        let mut e = Event::default();
        for (num, f) in fields(payload) {
            match (num, f) {
                (1, Field::Fixed64(v)) => e.wall_time = f64::from_le_bytes(v),
                (2, Field::Varint(v)) => e.step = v as i64,
                (3, Field::Bytes(v)) => e.file_version = Some(String::from_utf8(v).unwrap()),
                (5, Field::Bytes(summary)) => {
                    for (n, value) in fields(&summary) {
                        assert_eq!(n, 1, "Summary field {n}");
                        let Field::Bytes(value) = value else {
                            panic!("Summary.value is not a message")
                        };
                        let (mut tag, mut simple) = (None, None);
                        for (k, f) in fields(&value) {
                            match (k, f) {
                                (1, Field::Bytes(t)) => tag = Some(String::from_utf8(t).unwrap()),
                                (2, Field::Fixed32(v)) => simple = Some(f32::from_le_bytes(v)),
                                other => panic!("Summary.Value field {other:?}"),
                            }
                        }
                        e.values
                            .push((tag.unwrap(), simple.expect("no simple_value")));
                    }
                }
                other => panic!("Event field {other:?}"),
            }
        }
        out.push(e);
    }
    out
}

/// The one event file of a run, decoded.
fn run_events(dir: &Path) -> Vec<Event> {
    let files: Vec<PathBuf> = std::fs::read_dir(dir.join("tb"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    let name = files[0].file_name().unwrap().to_string_lossy().to_string();
    assert!(name.starts_with("events.out.tfevents."), "{name}");
    let events = read_events(&files[0]);
    assert_eq!(events[0].file_version.as_deref(), Some("brain.Event:2"));
    assert!(events[1..].iter().all(|e| e.values.len() == 1));
    events
}

/// Tag → (step → value) of the scalar events; every tag's steps rise strictly in file order
/// (TensorBoard drops a point that a later one at the same or an earlier step follows).
fn series(events: &[Event]) -> BTreeMap<String, BTreeMap<i64, f32>> {
    let mut out: BTreeMap<String, BTreeMap<i64, f32>> = BTreeMap::new();
    for e in &events[1..] {
        let (tag, v) = &e.values[0];
        let s = out.entry(tag.clone()).or_default();
        if let Some((&last, _)) = s.last_key_value() {
            assert!(e.step > last, "{tag}: step {} after {last}", e.step);
        }
        s.insert(e.step, *v);
    }
    out
}

/// A CSV as (header, rows).
fn csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines().filter(|l| !l.is_empty());
    let header = lines
        .next()
        .unwrap()
        .split(',')
        .map(str::to_string)
        .collect();
    let rows = lines
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect();
    (header, rows)
}

fn col(header: &[String], name: &str) -> usize {
    header.iter().position(|h| h == name).unwrap()
}

/// What the CSVs of the run in `dir` (of `envs` environments) say the event file must hold:
/// tag → step → value, the steps as the module's doc defines them.
fn expected(dir: &Path, envs: usize) -> BTreeMap<String, BTreeMap<i64, f32>> {
    let mut out: BTreeMap<String, BTreeMap<i64, f32>> = BTreeMap::new();
    let (lh, losses) = csv(&dir.join("losses.csv"));
    let (mh, metrics) = csv(&dir.join("metrics.csv"));
    let (eh, evals) = csv(&dir.join("eval.csv"));
    let (l_steps, l_eps) = (col(&lh, "env_steps"), col(&lh, "episodes"));
    for row in &losses {
        for (i, name) in lh.iter().enumerate() {
            // An empty field (a mean over no update) has no point.
            if i != l_steps && !row[i].is_empty() {
                out.entry(format!("train/{name}"))
                    .or_default()
                    .insert(row[l_steps].parse().unwrap(), row[i].parse().unwrap());
            }
        }
    }
    for row in &metrics {
        let episode: u64 = row[col(&mh, "episode")].parse().unwrap();
        let env: i64 = row[col(&mh, "env")].parse().unwrap();
        // The lockstep that ended it: the first losses row counting more episodes.
        let lockstep = losses
            .iter()
            .find(|l| l[l_eps].parse::<u64>().unwrap() > episode)
            .unwrap();
        let step = lockstep[l_steps].parse::<i64>().unwrap() - envs as i64 + env + 1;
        for (i, name) in mh.iter().enumerate() {
            if !["episode", "env", "wall_s"].contains(&name.as_str()) {
                let s = out.entry(format!("episode/{name}")).or_default();
                assert!(s.insert(step, row[i].parse().unwrap()).is_none());
            }
        }
    }
    let e_steps = col(&eh, "env_steps");
    for row in &evals {
        for (i, name) in eh.iter().enumerate() {
            if i != e_steps {
                out.entry(format!("eval/{name}"))
                    .or_default()
                    .insert(row[e_steps].parse().unwrap(), row[i].parse().unwrap());
            }
        }
    }
    out
}

/// A small run (tests/train.rs's `small_config`, learning a little later).
fn config(seed: u64, episodes: usize) -> TrainConfig {
    TrainConfig {
        seed,
        envs: 4,
        episodes,
        batch: 16,
        pixel_buffer: 400,
        latent_buffer: 4000,
        ae_updates_per_transition: 0.05,
        latent_updates_per_transition: 1.0,
        // Past the first lockstep that ends an episode (4 envs × at most 50 steps), so the
        // first losses.csv row has empty loss fields.
        learning_starts: 240,
        checkpoint_every: 4,
        eval_every: 4,
        eval_episodes: 4,
        threads: 2,
        ..Default::default()
    }
}

fn temp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("lagrasp-tb-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// A run's event file holds exactly its CSVs' values, at the steps the format defines, and
/// every field TensorBoard reads; a run stopped after a checkpoint, with events of the "killed"
/// process past it, and resumed, has the events of a run that ran through, once each.
#[test]
fn a_run_and_its_resume_write_the_events_of_their_csvs() {
    let (sc, dev) = (SceneSpec::default_scene(), ComputeDevice::Cpu);
    let cfg = config(7, 12);
    let through = temp("through");
    lagrasp::train::run(cfg.clone(), &sc, &dev, &through, &RunOptions::default()).unwrap();
    let events = run_events(&through);
    let got = series(&events);
    let want = expected(&through, cfg.envs);
    assert_eq!(
        got.keys().collect::<Vec<_>>(),
        want.keys().collect::<Vec<_>>()
    );
    assert_eq!(got, want);
    // The list is there, and every series has a point per row of its CSV.
    for tag in [
        "episode/ext_return",
        "episode/int_return",
        "episode/success",
        "episode/toppled",
        "episode/steps",
        "episode/imagined",
        "episode/itm_nodes",
        "train/rec_loss",
        "train/latent_live",
        "eval/success_rate",
    ] {
        assert!(got.contains_key(tag), "no {tag}");
    }
    assert_eq!(got["episode/ext_return"].len(), 12);
    // Losses before the first update are empty fields, and have no point (the config starts
    // learning after the first lockstep that ends an episode, so this path is taken).
    let (lh, losses) = csv(&through.join("losses.csv"));
    let rec = col(&lh, "rec_loss");
    assert!(losses[0][rec].is_empty(), "{:?}", losses[0]);
    assert_eq!(
        got["train/rec_loss"].len(),
        losses.iter().filter(|r| !r[rec].is_empty()).count()
    );
    assert_eq!(got["train/latent_live"].len(), losses.len());
    assert_eq!(got["eval/success_rate"].len(), 3);
    // Wall times: Unix seconds, in order, within the run's training time of its origin.
    let origin = events[0].wall_time;
    assert!(origin > 1.7e9, "{origin}");
    assert!(events
        .iter()
        .all(|e| e.wall_time >= origin && e.wall_time < origin + 3600.0));

    let killed = temp("killed");
    let halted = RunOptions {
        halt_after_checkpoint: Some(4),
        ..Default::default()
    };
    lagrasp::train::run(cfg.clone(), &sc, &dev, &killed, &halted).unwrap();
    let before = series(&run_events(&killed));
    assert!(before["episode/ext_return"].len() < 12);
    // Events the killed process wrote past its checkpoint: a frame at a late step.
    let file = std::fs::read_dir(killed.join("tb"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let mut extra = Vec::new();
    let e = lagrasp::tensorboard::Scalar {
        tag: "episode/ext_return".into(),
        step: 1_000_000,
        value: 10.0,
        wall_time: origin,
    };
    let event = lagrasp::tensorboard::proto::Event {
        wall_time: e.wall_time,
        step: e.step,
        what: Some(lagrasp::tensorboard::proto::What::Summary(
            lagrasp::tensorboard::proto::Summary {
                value: vec![lagrasp::tensorboard::proto::Value {
                    tag: e.tag,
                    kind: Some(lagrasp::tensorboard::proto::Kind::SimpleValue(e.value)),
                }],
            },
        )),
    };
    lagrasp::tensorboard::frame(&prost::Message::encode_to_vec(&event), &mut extra);
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(&file)
        .unwrap();
    std::io::Write::write_all(&mut f, &extra).unwrap();
    drop(f);
    assert!(series(&read_events(&file))["episode/ext_return"].contains_key(&1_000_000));
    let resumed = RunOptions {
        resume: true,
        ..Default::default()
    };
    lagrasp::train::run(cfg.clone(), &sc, &dev, &killed, &resumed).unwrap();
    // One file (the killed process's replaced), its events those of the run that ran through.
    let after = series(&run_events(&killed));
    assert_eq!(after, got);

    // `report --tensorboard` writes the same events for a finished run that has none.
    std::fs::remove_dir_all(through.join("tb")).unwrap();
    std::fs::write(through.join(lagrasp::run_dir::DONE_FILE), "{}").unwrap();
    let wrote = lagrasp::report::tensorboard(std::slice::from_ref(&through)).unwrap();
    assert_eq!(wrote, vec![through.clone()]);
    assert_eq!(series(&run_events(&through)), got);
    // A second call leaves it alone.
    assert!(lagrasp::report::tensorboard(std::slice::from_ref(&through))
        .unwrap()
        .is_empty());
    let _ = std::fs::remove_dir_all(&through);
    let _ = std::fs::remove_dir_all(&killed);
}

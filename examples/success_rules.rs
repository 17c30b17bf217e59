//! Which success test credits only grips (docs/history/2026-12-15-success-means-a-grasp.md): on every
//! embedded scene, each combination of `task.check_direction` and `task.success_test`, with the
//! real hand and with a hand that never closes (`hand.close_deg = -open_deg`, the one change),
//! under uniform random actions, the scripted oracle, and the oracle under §V's σ = 0.35 noise.
//! Prints success, topple and, of the successes, the share with fingers on both sides of the
//! glass through the check. Usage:
//! `cargo run --release --example success_rules -- EPISODES SEED [SCENE...]`
//! (default scenes: all embedded ones).
use lagrasp::eval::{run_episodes_with, ActionNoise, EvalSummary};
use lagrasp::policy::BaselinePolicy;
use lagrasp::scene::{CheckDirection, SceneSpec, SuccessTest, EMBEDDED_SCENES};

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        a.len() >= 3,
        "usage: success_rules EPISODES SEED [SCENE...]"
    );
    let n: usize = a[1].parse()?;
    let seed: u64 = a[2].parse()?;
    let names: Vec<String> = if a.len() > 3 {
        a[3..].to_vec()
    } else {
        EMBEDDED_SCENES.iter().map(|(n, _)| n.to_string()).collect()
    };
    println!(
        "scene | check_direction | success_test | hand | policy | success | topple | gripped share"
    );
    for name in &names {
        let shipped = SceneSpec::embedded(name)?;
        for dir in [
            CheckDirection::OppositeLastMove,
            CheckDirection::TowardStart,
        ] {
            for test in [SuccessTest::Distance, SuccessTest::Grip] {
                for open in [false, true] {
                    let mut sc = shipped.clone();
                    sc.task.check_direction = dir;
                    sc.task.success_test = test;
                    if open {
                        sc.hand.close_deg = -sc.hand.open_deg;
                    }
                    for (pol, sigma) in [("random", 0.0), ("scripted", 0.0), ("scripted", 0.35)] {
                        let mut base = BaselinePolicy::parse(pol, 8, seed)?;
                        let mut noise = ActionNoise::new(sigma, seed);
                        let rec = run_episodes_with(&sc, n, 8, seed, 2, |env, out| {
                            base.act(env, out);
                            noise.apply(out);
                            Ok(())
                        })?;
                        let s = EvalSummary::from_records(&rec);
                        let grips = s
                            .gripped_share
                            .map_or("-".to_string(), |g| format!("{:.1}%", 100.0 * g));
                        println!(
                            "{name} | {dir:?} | {test:?} | {} | {pol}{} | {:.1}% | {:.1}% | {grips}",
                            if open { "open" } else { "real" },
                            if sigma > 0.0 { " σ0.35" } else { "" },
                            100.0 * s.success_rate,
                            100.0 * s.topple_rate,
                        );
                    }
                }
            }
        }
    }
    Ok(())
}

//! A scripted oracle (privileged state) that aims `margin` degrees short of the glass and
//! closes within `tol` of that aim, under §V's exploration noise: does any policy do much better
//! under σ = 0.35 than the plain oracle (36%)? docs/RESULTS.md has the figures. Usage:
//! `cargo run --release --example careful_oracle -- SCENE.toml SIGMA`.
use lagrasp::eval::{run_episodes_with, ActionNoise, EvalSummary};
use lagrasp::policy::aimed_action;
use lagrasp::scene::SceneSpec;

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    let scene = SceneSpec::load(std::path::Path::new(&a[1]))?;
    let sigma: f32 = a[2].parse()?;
    for margin in [0.0f32, 2.0, 4.0, 6.0, 8.0] {
        for tol in [1.0f32, 3.0, 5.0] {
            let mut noise = ActionNoise::new(sigma, 1);
            let rec = run_episodes_with(&scene, 300, 8, 1, 1, |env, out| {
                out.clear();
                out.extend(env.worlds().iter().map(|w| {
                    aimed_action(&w.privileged(), w.scene().arm.max_step_deg, margin, tol)
                }));
                noise.apply(out);
                Ok(())
            })?;
            let s = EvalSummary::from_records(&rec);
            println!(
                "margin {margin:>4} tol {tol:>3}: success {:.1}% topple {:.1}% return {:+.2} steps {:.1}",
                100.0 * s.success_rate,
                100.0 * s.topple_rate,
                s.mean_return,
                s.mean_steps
            );
        }
    }
    Ok(())
}

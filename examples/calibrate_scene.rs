//! Scene calibration under §V's exploration noise (docs/history/2026-12-13-reproducing-v.md):
//! the scripted oracle, a careful oracle (aims `margin`° short of the glass and closes within
//! `tol`° of that aim; the best of six is printed) and uniform random actions, on SCENE with
//! dotted-key overrides. Usage:
//! `cargo run --release --example calibrate_scene -- SCENE.toml SIGMA EPISODES [key=value...]`,
//! e.g. `... scenes/nico_grasp_author.toml 0.35 300 task.close_motion=hold hand.reach=0.17`.
use lagrasp::eval::{run_episodes_with, ActionNoise, EvalSummary};
use lagrasp::policy::{aimed_action, BaselinePolicy};
use lagrasp::scene::SceneSpec;

/// Sets the dotted `key` (e.g. `hand.reach`) to `val`, a TOML value or else a bare string.
fn set(v: &mut toml::Value, key: &str, val: &str) -> anyhow::Result<()> {
    let (path, leaf) = key.rsplit_once('.').unwrap_or(("", key));
    let mut cur = v;
    for p in path.split('.').filter(|p| !p.is_empty()) {
        cur = cur
            .get_mut(p)
            .ok_or_else(|| anyhow::anyhow!("no table `{p}` in `{key}`"))?;
    }
    let parsed: toml::Value = toml::from_str::<toml::Table>(&format!("x = {val}"))
        .map(|t| t["x"].clone())
        .unwrap_or_else(|_| toml::Value::String(val.into()));
    cur.as_table_mut()
        .ok_or_else(|| anyhow::anyhow!("`{path}` is not a table"))?
        .insert(leaf.into(), parsed);
    Ok(())
}

fn line(name: &str, s: &EvalSummary) {
    let grips = s
        .gripped_share
        .map_or("-".to_string(), |g| format!("{:.1}%", 100.0 * g));
    println!(
        "  {name:<22} success {:5.1}% (gripped {grips}) topple {:5.1}% return {:+.2} steps {:.1}",
        100.0 * s.success_rate,
        100.0 * s.topple_rate,
        s.mean_return,
        s.mean_steps
    );
}

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    anyhow::ensure!(
        a.len() >= 4,
        "usage: calibrate_scene SCENE.toml SIGMA EPISODES [key=value...]"
    );
    let mut v: toml::Value = toml::from_str(&std::fs::read_to_string(&a[1])?)?;
    let sigma: f32 = a[2].parse()?;
    let n: usize = a[3].parse()?;
    for kv in &a[4..] {
        let (k, val) = kv
            .split_once('=')
            .ok_or_else(|| anyhow::anyhow!("`{kv}` is not key=value"))?;
        set(&mut v, k, val)?;
    }
    let scene = SceneSpec::from_toml_str(&toml::to_string(&v)?, "probe")?;
    println!("{}", a[4..].join(" "));
    let mut best = (f64::MIN, String::new());
    for margin in [0.0f32, 3.0, 6.0] {
        for tol in [1.0f32, 4.0] {
            let mut noise = ActionNoise::new(sigma, 1);
            let rec = run_episodes_with(&scene, n, 8, 1, 1, |env, out| {
                out.clear();
                out.extend(env.worlds().iter().map(|w| {
                    aimed_action(&w.privileged(), w.scene().arm.max_step_deg, margin, tol)
                }));
                noise.apply(out);
                Ok(())
            })?;
            let s = EvalSummary::from_records(&rec);
            if margin == 0.0 && tol == 1.0 {
                line("oracle+noise", &s);
            }
            if s.mean_return > best.0 {
                best = (s.mean_return, format!("careful m{margin} t{tol}"));
                line(&best.1.clone(), &s);
            }
        }
    }
    let mut pol = BaselinePolicy::parse("random", 8, 1)?;
    let rec = run_episodes_with(&scene, n, 8, 1, 1, |env, out| {
        pol.act(env, out);
        Ok(())
    })?;
    line("random", &EvalSummary::from_records(&rec));
    Ok(())
}

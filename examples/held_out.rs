//! The held-out evaluation `lagrasp report` gives a finished `reproduce` run, for any run folder
//! (a `train` probe has no `done.json`, so `report` skips it): the final mean action on the 200
//! placements of `report::HELD_OUT_SEED`, without and with σ = 0.35; saved as the folder's
//! `held_out.json`. Usage: `cargo run --release --example held_out -- RUN_DIR...`.
use anyhow::Context;

fn main() -> anyhow::Result<()> {
    for dir in std::env::args().skip(1) {
        let h = lagrasp::report::held_out(dir.as_ref(), lagrasp::report::HELD_OUT_EPISODES)?
            .with_context(|| format!("{dir}: no policy.bin or scene.toml"))?;
        println!("{dir}: {}", serde_json::to_string(&h)?);
    }
    Ok(())
}

//! The `lagrasp` command line. Parsing only: every command calls into the library.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};

/// rapier allocates inside every step; glibc malloc serialises the worker threads there.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use lagrasp::eval::{run_episodes_with, ActionNoise, EvalPolicy, EvalSummary, Tracer};
use lagrasp::gpu::{ComputeDevice, DeviceChoice};
use lagrasp::policy::BaselinePolicy;
use lagrasp::render::{save_grid_png, Renderer, FRAME_LEN};
use lagrasp::scene::SceneSpec;
use lagrasp::sim::{threads_or_all, VecEnv};

#[derive(Parser)]
#[command(
    name = "lagrasp",
    version,
    about = "Deep ICAC + LA-Imagination: grasping from pixels (or from the true state)"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Args, Clone)]
struct Common {
    /// Scene file (TOML), or the name of an embedded scene (nico_grasp, nico_grasp_author,
    /// nico_grasp_calibrated); the embedded scenes/nico_grasp.toml when absent.
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Master seed; every environment's seed derives from it.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
}

/// Where the computation runs (`lagrasp devices` lists the adapters).
#[derive(Args, Clone)]
struct DeviceArgs {
    /// `auto` (a hardware GPU if there is one, else the CPU), `cpu`, or `gpu` (fails without a
    /// GPU adapter).
    #[arg(long, env = "LAGRASP_DEVICE", default_value = "auto")]
    device: DeviceChoice,
    /// Accept a software adapter (Mesa's llvmpipe) for `--device gpu`; it is slower than the CPU.
    #[arg(long)]
    allow_software_adapter: bool,
}

impl DeviceArgs {
    fn resolve(&self) -> Result<ComputeDevice> {
        ComputeDevice::resolve(self.device, self.allow_software_adapter)
    }
}

#[derive(Subcommand)]
enum Cmd {
    /// List the GPU adapters wgpu finds, their key limits, and the path `--device auto` takes.
    Devices {
        /// One JSON object per adapter, then one for the choice.
        #[arg(long)]
        json: bool,
    },
    /// Write the camera frames of N environments (or of one scripted episode) as a PNG.
    Render {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        device: DeviceArgs,
        /// Environments in the grid.
        #[arg(long, default_value_t = 8)]
        envs: usize,
        /// Random-policy steps to take before the snapshot (0 = first frames of episodes).
        #[arg(long, default_value_t = 0)]
        steps: usize,
        /// Record one episode, one frame per step, instead of a grid of environments.
        #[arg(long)]
        episode: bool,
        /// The policy of `--episode`: `scripted`, `random` or `checkpoint:DIR`.
        #[arg(long, default_value = "scripted")]
        policy: String,
        /// Upscaling factor of each 64x32 frame.
        #[arg(long, default_value_t = 6)]
        scale: usize,
        #[arg(long)]
        out: PathBuf,
    },
    /// Evaluate a policy: success rate, topple rate, mean return, mean episode length.
    Eval {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        device: DeviceArgs,
        /// `scripted` (privileged oracle), `random`, or `checkpoint:DIR` (a trained actor's mean
        /// action, from frames only).
        #[arg(long, default_value = "scripted")]
        policy: String,
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        #[arg(long, default_value_t = 8)]
        envs: usize,
        /// σ of Gaussian noise added to every action, clipped to [-1, 1] (§V's exploration:
        /// 0.35): what the policy is worth under the training behaviour's noise.
        #[arg(long, default_value_t = 0.0)]
        noise: f32,
        /// Write every step of the kept episodes as CSV: shoulder and glass angles, hand-glass
        /// distance, tilt, finger contacts, the action, V(φ) (with --critic) and the outcome.
        #[arg(long)]
        trace: Option<PathBuf>,
        /// A run folder whose critic V (through its own encoder) scores each traced state.
        #[arg(long, requires = "trace")]
        critic: Option<PathBuf>,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Can a trained run's networks tell states apart? Encoder liveness per layer, φ's spread,
    /// and how V and the actor vary over a seeded set of states.
    Inspect {
        #[command(flatten)]
        common: Common,
        /// The run folder (its policy.bin; measured on the CPU twin of its networks, on its
        /// scene.toml unless --scene names another).
        #[arg(long)]
        run: PathBuf,
        /// Environments rendered at each step.
        #[arg(long, default_value_t = 64)]
        envs: usize,
        /// Random steps (hand open) per environment; each step's frames are measured.
        #[arg(long, default_value_t = 6)]
        steps: usize,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Reproduce §V: Table I, Fig. 4 and Fig. 5 (3 variants × K seeds, LA at several D_max).
    /// Finished runs are not redone; interrupted ones resume from their checkpoint.
    Reproduce {
        /// `paper` (10K episodes, 5 seeds), `cpu` (3 seeds × 800 episodes, sized for 2 cores), `smoke`
        /// (a minute).
        #[arg(long, value_enum, default_value = "cpu")]
        preset: lagrasp::reproduce::PresetName,
        /// Seeds per variant (default: the preset's).
        #[arg(long)]
        seeds: Option<usize>,
        /// Seeds of Fig. 5's runs at D_max other than Table I's (default: all seeds).
        #[arg(long)]
        fig5_seeds: Option<usize>,
        /// Runs at once (default: the number of cores).
        #[arg(long)]
        jobs: Option<usize>,
        /// Scene file (TOML); the preset's embedded scene (scenes/nico_grasp_calibrated.toml) when
        /// absent. Saved as DIR/scene.toml.
        #[arg(long)]
        scene: Option<PathBuf>,
        #[command(flatten)]
        device: DeviceArgs,
        /// Output folder: runs/, preset.toml, scene.toml, table1.md, fig4.png, fig5.png.
        #[arg(long, default_value = "runs/reproduce")]
        out: PathBuf,
        /// Run only shard I of K (0-based): the runs at positions i of the preset's run list
        /// with i mod K = I, and no report (`lagrasp report DIR` afterwards). Without it, a Slurm
        /// array task's SLURM_ARRAY_TASK_ID and SLURM_ARRAY_TASK_COUNT (or _MIN/_MAX) set it.
        #[arg(long, value_name = "I/K")]
        shard: Option<String>,
        /// Print the runs with their shard (of K, default 1), state and estimated time left,
        /// and run nothing.
        #[arg(long, value_name = "K", num_args = 0..=1, default_missing_value = "1")]
        plan: Option<usize>,
        /// Print the summary as one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Rebuild table1.md, fig4.png and fig5.png from the finished runs under DIR... (runs from
    /// several machines merge).
    Report {
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Where to write (default: the first DIR). Its preset.toml, if any, sets D_max and the
        /// smoothing.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Episodes of each run's held-out evaluation (its final mean action on glass
        /// placements no training or greedy episode used; kept in the run's held_out.json);
        /// 0: none. Default: the preset's (preset.toml's name: 4 for `smoke`, else 200), as
        /// `reproduce` evaluates, so a sharded sweep's report equals one process's.
        #[arg(long)]
        held_out: Option<usize>,
        /// Also write the TensorBoard event files (DIR/tb/) of finished runs that have none
        /// (runs of versions before 2026-12-16); `train` writes them as it runs.
        #[arg(long)]
        tensorboard: bool,
    },
    /// Train Deep ICAC (+ imagination) from pixels or the state: Algorithm 2 over N environments.
    Train {
        /// TOML config (every field optional; paper defaults); the resolved one goes to DIR.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Imagination: `la`, `static` or `none` (overrides the config).
        #[arg(long)]
        variant: Option<lagrasp::imagination::ImaginationKind>,
        /// Episodes (overrides the config).
        #[arg(long)]
        episodes: Option<usize>,
        /// Environments in lockstep (overrides the config).
        #[arg(long)]
        envs: Option<usize>,
        /// Master seed (overrides the config).
        #[arg(long)]
        seed: Option<u64>,
        /// What φ is: `pixels` (the paper) or `state` (the world's true state; overrides the
        /// config's `observation`).
        #[arg(long)]
        observation: Option<lagrasp::config::Observation>,
        /// Scene file (TOML); the embedded scenes/nico_grasp.toml when absent, or with
        /// `--resume` the run's own DIR/scene.toml.
        #[arg(long)]
        scene: Option<PathBuf>,
        #[command(flatten)]
        device: DeviceArgs,
        /// Run directory: config.toml, scene.toml, metrics.csv, losses.csv, checkpoint.bin.
        #[arg(long, default_value = "runs/latest")]
        out: PathBuf,
        /// Continue the run in DIR from its last checkpoint (its config.toml and scene.toml;
        /// `--episodes` may raise the target).
        #[arg(long, value_name = "DIR", conflicts_with_all = ["config", "variant", "envs", "seed", "observation", "out"])]
        resume: Option<PathBuf>,
        /// Replace the run already in `--out` (its checkpoint and files) instead of refusing.
        #[arg(long, conflicts_with = "resume")]
        overwrite: bool,
        /// Print the summary as one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Step N environments through the actions in a file and write what they returned (frames,
    /// final frames, rewards, flags) as raw arrays: the Rust side of the Python package's
    /// bit-for-bit test, and a replay tool.
    Rollout {
        #[command(flatten)]
        common: Common,
        #[command(flatten)]
        device: DeviceArgs,
        #[arg(long)]
        envs: usize,
        /// Little-endian f32 `[steps, envs, 2]` (a_shoulder, a_hand).
        #[arg(long)]
        actions: PathBuf,
        /// Folder for obs.u8, final_obs.u8 (`--obs-mode state`: obs.f32, final_obs.f32),
        /// reward.f32 and flags.u8 (`lagrasp::vector_env::rollout`).
        #[arg(long)]
        out: PathBuf,
        /// What `obs` holds: `rgb`, the frames, or `state`, the world's state `[16]` f32
        /// (`lagrasp::sim::state`; nothing is rendered and `--device` is not used).
        #[arg(long, default_value = "rgb", value_parser = lagrasp::vector_env::ObsMode::NAMES)]
        obs_mode: String,
        /// `--obs-mode state`: entry 7 of the state is t / T (`false`: 0), as `state_time`.
        #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
        state_time: bool,
    },
    /// Throughput benchmarks.
    Bench {
        what: BenchKind,
        #[arg(long)]
        scene: Option<PathBuf>,
        #[arg(long, default_value_t = 64)]
        envs: usize,
        /// Thread counts, comma-separated (e.g. `1,2`); one result line each.
        #[arg(long, value_delimiter = ',', default_value = "1,2")]
        threads: Vec<usize>,
        /// Seconds per measurement.
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// One JSON object per line.
        #[arg(long)]
        json: bool,
        /// ITM nodes / local models (`local-models`, `itm`).
        #[arg(long, default_value_t = 1000)]
        nodes: usize,
        /// Queries per batched evaluation (`local-models`).
        #[arg(long, default_value_t = 4096)]
        batch: usize,
        /// `learner`: draw each Eq. 5 minibatch from a buffer of N frames (a replay buffer's
        /// size, e.g. 60000) instead of the same 64 frames every update.
        #[arg(long, default_value_t = 0)]
        frame_pool: usize,
        /// `train`: measure from the checkpoint of the run in DIR (its buffers, ITM, local
        /// models and networks, on its scene.toml and config) instead of after a fill.
        #[arg(long)]
        from: Option<PathBuf>,
        /// `train`: what φ is, `pixels` or `state` (`observation` of the config).
        #[arg(long, default_value = "pixels")]
        observation: lagrasp::config::Observation,
        /// `physics`: how worlds are shared among threads (`stealing` or `pinned`).
        #[arg(long, default_value = "stealing")]
        schedule: ScheduleArg,
        /// `local-models`: the CPU path or the GPU twin.
        #[command(flatten)]
        device: DeviceArgs,
    },
}

#[derive(Clone, Copy, ValueEnum)]
enum BenchKind {
    /// Agent steps/s of the VecEnv (random policy).
    Physics,
    /// Agent steps/s with every frame rendered on the CPU (what the Python GraspVectorEnv
    /// computes each step; random policy).
    Env,
    /// Frames/s of the CPU renderer.
    RenderCpu,
    /// Frames/s of the GPU batch renderer (upload + one dispatch; with and without readback).
    /// Runs on whatever adapter there is, software ones included (it says which); printed once.
    RenderGpu,
    /// Local-model evaluations/s (batched) and training steps/s.
    LocalModels,
    /// Nearest-node queries/s of the ITM (one thread; printed once).
    Itm,
    /// Learner updates/s at batch 64: `learner-ae` (Eq. 5) and `learner-latent` (critic + CACLA).
    Learner,
    /// End-to-end environment steps/s of Algorithm 2 at the paper's update ratios.
    Train,
    /// This CPU's FP32 FLOP limit: a compute-bound FMA loop at the learner's SIMD level, on
    /// every thread of `--threads` at once.
    FmaPeak,
}

#[derive(Clone, Copy, ValueEnum)]
enum ScheduleArg {
    Stealing,
    Pinned,
}

fn main() -> Result<()> {
    lagrasp::gpu::quiet_headless_device_select();
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Devices { json } => {
            let adapters = lagrasp::gpu::list_adapters();
            for a in &adapters {
                if json {
                    println!("{}", serde_json::to_string(a)?);
                } else {
                    println!(
                        "{} ({}, {}, {}): {} storage buffers/stage, {} invocations/workgroup, \
                         {} workgroups/dim, {} MiB storage binding",
                        a.name,
                        a.device_type,
                        a.backend,
                        if a.is_hardware() {
                            "hardware"
                        } else {
                            "software"
                        },
                        a.max_storage_buffers_per_shader_stage,
                        a.max_compute_invocations_per_workgroup,
                        a.max_compute_workgroups_per_dimension,
                        a.max_storage_buffer_binding_size >> 20
                    );
                }
            }
            let auto = adapters.iter().find(|a| a.is_hardware());
            let pick = auto.map_or("cpu".to_string(), |a| format!("gpu ({})", a.name));
            if json {
                println!(
                    "{}",
                    serde_json::json!({ "adapters": adapters.len(), "auto": pick })
                );
            } else {
                if adapters.is_empty() {
                    println!("no GPU adapter found");
                }
                println!("--device auto picks: {pick}");
            }
        }
        Cmd::Reproduce {
            preset,
            seeds,
            fig5_seeds,
            jobs,
            scene,
            device,
            out,
            shard,
            plan,
            json,
        } => {
            let preset = lagrasp::reproduce::Preset::get(preset).with_seeds(seeds, fig5_seeds)?;
            let jobs = jobs.unwrap_or_else(|| threads_or_all(0));
            if let Some(k) = plan {
                let (runs, rate, length, source) = lagrasp::reproduce::plan(&preset, &out, k)?;
                if json {
                    println!("{}", serde_json::to_string(&runs)?);
                    return Ok(());
                }
                println!(
                    "{} runs of {} episodes in {}, {k} shard(s); estimates at {rate:.2} env \
                     steps/s and {length:.1} steps per episode ({source})",
                    runs.len(),
                    preset.episodes,
                    out.display()
                );
                println!(
                    "{:<14} {:>5} {:>8} {:>9} {:>9}",
                    "run", "shard", "state", "episodes", "est. h"
                );
                for r in &runs {
                    println!(
                        "{:<14} {:>5} {:>8} {:>9} {:>9.2}",
                        r.name,
                        r.shard,
                        r.state,
                        r.episodes_done,
                        r.est_s / 3600.0
                    );
                }
                let per_shard: Vec<f64> = (0..k)
                    .map(|i| runs.iter().filter(|r| r.shard == i).map(|r| r.est_s).sum())
                    .collect();
                // The rate is each run's own while others ran beside it, so J at once take
                // about 1/J of the sum.
                let at_once = jobs.max(1) as f64;
                for (i, t) in per_shard.iter().enumerate() {
                    println!(
                        "shard {i}: {:.2} h of runs, about {:.2} h with {at_once} at once (--jobs)",
                        t / 3600.0,
                        t / 3600.0 / at_once
                    );
                }
                if k > 1 {
                    println!(
                        "the array's wall time is about its longest shard's: {:.2} h",
                        per_shard.iter().cloned().fold(0.0, f64::max) / 3600.0 / at_once
                    );
                }
                println!(
                    "a run stopped before its first checkpoint (every `checkpoint_every` \
                     episodes) starts over: it shows as new"
                );
                return Ok(());
            }
            let shard = match shard {
                Some(text) => Some(lagrasp::reproduce::Shard::parse(&text)?),
                None => lagrasp::reproduce::Shard::from_slurm(|k| std::env::var(k).ok())?,
            };
            if let Some(sh) = shard {
                eprintln!(
                    "reproduce: shard {} of {} (runs i with i mod {} = {}){}",
                    sh.index,
                    sh.count,
                    sh.count,
                    sh.index,
                    if std::env::var("SLURM_ARRAY_TASK_ID").is_ok() {
                        ", from the Slurm array"
                    } else {
                        ""
                    }
                );
            }
            let dev = device.resolve()?;
            let scene = match scene {
                Some(p) => SceneSpec::load_arg(&p)?,
                None => SceneSpec::embedded(&preset.scene)?,
            };
            eprintln!(
                "reproduce: preset {}, {} runs of {} episodes, {jobs} at once, device {}, out {}",
                preset.name.name(),
                preset.runs().len(),
                preset.episodes,
                dev.describe(),
                out.display()
            );
            let opts = lagrasp::reproduce::ReproduceOptions {
                jobs,
                verbose: true,
                shard,
            };
            let s = lagrasp::reproduce::reproduce(preset, &scene, &dev, &out, &opts)?;
            if json {
                println!("{}", serde_json::to_string(&s)?);
            } else if let Some(sh) = shard {
                println!(
                    "shard {} of {}: {} runs: {} already finished, {} resumed, {} started, {} left to another process; {:.0} s. When every shard has finished: lagrasp report {}",
                    sh.index, sh.count, s.runs, s.skipped, s.resumed, s.started, s.busy, s.wall_s, out.display()
                );
            } else if s.report_files.is_empty() {
                println!(
                    "{} runs: {} already finished, {} resumed, {} started, {} left to another process; {:.0} s. The last call to finish writes the report (or: lagrasp report {})",
                    s.runs, s.skipped, s.resumed, s.started, s.busy, s.wall_s, out.display()
                );
            } else {
                println!(
                    "{} runs: {} already finished, {} resumed, {} started; {:.0} s. Wrote into {}: {}",
                    s.runs, s.skipped, s.resumed, s.started, s.wall_s, out.display(), s.report_files.join(", ")
                );
            }
        }
        Cmd::Report {
            dirs,
            out,
            held_out,
            tensorboard,
        } => {
            if tensorboard {
                for dir in lagrasp::report::tensorboard(&dirs)? {
                    eprintln!("wrote {}", dir.join(lagrasp::tensorboard::TB_DIR).display());
                }
            }
            let out = out.unwrap_or_else(|| dirs[0].clone());
            let preset = lagrasp::reproduce::Preset::of_report(&dirs, &out)?;
            let held_out = held_out.unwrap_or_else(|| preset.held_out_episodes());
            let s = lagrasp::report::report(&dirs, &out, &preset.protocol(), held_out)?;
            print!("{}", s.table);
            eprintln!(
                "{} finished runs; wrote into {}: {}",
                s.runs,
                out.display(),
                s.files.join(", ")
            );
        }
        Cmd::Train {
            config,
            variant,
            episodes,
            envs,
            seed,
            observation,
            scene,
            device,
            out,
            resume,
            overwrite,
            json,
        } => {
            let out = resume.clone().unwrap_or(out);
            let mut cfg = match (&resume, &config) {
                (Some(dir), _) => lagrasp::config::TrainConfig::load(&dir.join("config.toml"))?,
                (None, Some(p)) => lagrasp::config::TrainConfig::load(p)?,
                (None, None) => lagrasp::config::TrainConfig::default(),
            };
            if let Some(v) = variant {
                cfg.variant = v;
            }
            if let Some(e) = episodes {
                cfg.episodes = e;
            }
            if let Some(n) = envs {
                cfg.envs = n;
            }
            if let Some(s) = seed {
                cfg.seed = s;
            }
            if let Some(o) = observation {
                cfg.observation = o;
            }
            cfg.validate().context("invalid command-line overrides")?;
            // A resumed run continues on the scene it saved, unless --scene names one (which
            // `train::run` checks against it).
            let saved = resume
                .as_ref()
                .map(|d| d.join(lagrasp::run_dir::SCENE_FILE))
                .filter(|p| p.exists());
            let scene = SceneSpec::load_or_default(scene.as_deref().or(saved.as_deref()))?;
            let dev = device.resolve()?;
            eprintln!(
                "train{}: variant {}, observation {}, {} episodes, {} envs, seed {}, device {}, out {}",
                if resume.is_some() { " (resumed)" } else { "" },
                cfg.variant.name(),
                cfg.observation.name(),
                cfg.episodes,
                cfg.envs,
                cfg.seed,
                dev.describe(),
                out.display()
            );
            let opts = lagrasp::train::RunOptions {
                progress: !json,
                resume: resume.is_some(),
                overwrite,
                halt_after_checkpoint: None,
                threads: None,
            };
            let s = lagrasp::train::run(cfg, &scene, &dev, &out, &opts)?;
            if json {
                println!("{}", serde_json::to_string(&s)?);
            } else {
                println!(
                    "{} episodes, {} env steps in {:.1} s{} ({:.2} steps/s): mean return {:.3}, success {:.1}%, {} ITM nodes",
                    s.episodes,
                    s.env_steps,
                    s.wall_s,
                    if opts.resume { " of training over all its calls" } else { "" },
                    s.env_steps_per_s,
                    s.mean_ext_return,
                    100.0 * s.success_rate,
                    s.itm_nodes
                );
                if let (Some(g), Some(r)) = (s.greedy_success_rate, s.greedy_mean_return) {
                    println!("mean action in the last greedy evaluation: success {:.1}%, mean return {r:.3}", 100.0 * g);
                }
            }
        }
        Cmd::Render {
            common,
            device,
            envs,
            steps,
            episode,
            policy,
            scale,
            out,
        } => {
            let scene = SceneSpec::load_or_default(common.scene.as_deref())?;
            let dev = device.resolve()?;
            let mut renderer = Renderer::new(&dev, &scene)?;
            let mut frames = Vec::new();
            let gif = out
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("gif"));
            anyhow::ensure!(
                episode || !gif,
                "{}: a GIF is an episode's: add --episode",
                out.display()
            );
            let cols = if episode {
                let mut pol = EvalPolicy::parse(&policy, 1, common.seed, &scene, &dev)?;
                let (f, rewards, o) =
                    lagrasp::eval::record_episode(&scene, &mut pol, common.seed, &mut renderer)?;
                frames = f;
                eprintln!(
                    "{policy} episode: {} steps, return {}, success {}, toppled {}",
                    o.episode_steps, o.episode_return, o.success, o.toppled
                );
                if gif {
                    lagrasp::render::save_episode_gif(&frames, &rewards, scale.max(1), &out)?;
                    eprintln!(
                        "wrote {} frame(s) to {} ({} renderer)",
                        frames.len() / FRAME_LEN,
                        out.display(),
                        renderer.kind()
                    );
                    return Ok(());
                }
                8
            } else {
                let mut env =
                    VecEnv::new(&scene, envs, common.seed, threads_or_all(common.threads))?;
                let mut policy = BaselinePolicy::parse("random", envs, common.seed)?;
                let (mut actions, mut outs) = (Vec::new(), Vec::new());
                for _ in 0..steps {
                    policy.act(&env, &mut actions);
                    env.step(&actions, &mut outs);
                }
                env.render(&mut renderer, &mut frames)?;
                (envs as f64).sqrt().ceil() as usize
            };
            save_grid_png(&frames, cols, scale.max(1), &out)?;
            eprintln!(
                "wrote {} frame(s) to {} ({} renderer)",
                frames.len() / FRAME_LEN,
                out.display(),
                renderer.kind()
            );
        }
        Cmd::Inspect {
            common,
            run,
            envs,
            steps,
            json,
        } => {
            // The run's own scene (its DIR/scene.toml) unless --scene names another: frames of
            // another scene are not the states its networks learnt on.
            let saved = Some(run.join(lagrasp::run_dir::SCENE_FILE)).filter(|p| p.exists());
            let scene = SceneSpec::load_or_default(common.scene.as_deref().or(saved.as_deref()))?;
            let learner = lagrasp::run_dir::load_policy(&run, &ComputeDevice::Cpu)?;
            let state = lagrasp::config::TrainConfig::state_spec_of_run(&run)?;
            let i = lagrasp::inspect::inspect(&learner, &scene, envs, steps, common.seed, state)?;
            if json {
                println!("{}", serde_json::to_string(&i)?);
            } else {
                let convs = match i.conv_live {
                    Some([c1, c2, c3]) => format!(
                        "live conv1 {:.0}%, conv2 {:.0}%, conv3 {:.0}%",
                        100.0 * c1,
                        100.0 * c2,
                        100.0 * c3
                    ),
                    None => "φ is the state (no encoder)".into(),
                };
                println!(
                    "{} frames: {convs}, φ {:.0}% of units; \
                     φ spread {:.3e} (relative {:.3e}); V {:.3} ± {:.3e}, {:.0}% of the critic's hidden units live; \
                     Ac [{:.3} ± {:.3e}, {:.3} ± {:.3e}]",
                    i.frames,
                    100.0 * i.latent_live,
                    i.latent_spread,
                    i.latent_cv,
                    i.value_mean,
                    i.value_std,
                    100.0 * i.critic_live,
                    i.action_mean[0],
                    i.action_std[0],
                    i.action_mean[1],
                    i.action_std[1]
                );
            }
        }
        Cmd::Eval {
            common,
            device,
            policy,
            episodes,
            envs,
            noise,
            trace,
            critic,
            json,
        } => {
            anyhow::ensure!(
                noise.is_finite() && noise >= 0.0,
                "--noise must be finite and >= 0, got {noise}"
            );
            anyhow::ensure!(episodes >= 1, "--episodes must be at least 1, got 0");
            anyhow::ensure!(envs >= 1, "--envs must be at least 1, got 0");
            let scene = SceneSpec::load_or_default(common.scene.as_deref())?;
            let dev = device.resolve()?;
            let mut pol = EvalPolicy::parse(&policy, envs, common.seed, &scene, &dev)?;
            let mut noise = ActionNoise::new(noise, common.seed);
            let critic_dir = critic.clone();
            let critic = match &critic {
                Some(dir) => Some((
                    lagrasp::run_dir::load_policy(dir, &dev)?,
                    Renderer::new(&dev, &scene)?,
                )),
                None => None,
            };
            let critic_state = match &critic_dir {
                Some(dir) => lagrasp::config::TrainConfig::state_spec_of_run(dir)?,
                None => None,
            };
            let mut tracer = trace.as_ref().map(|_| {
                let mut t = Tracer::new(critic);
                t.critic_state = critic_state;
                t
            });
            let t0 = std::time::Instant::now();
            let records = run_episodes_with(
                &scene,
                episodes,
                envs,
                common.seed,
                threads_or_all(common.threads),
                |env, out| {
                    pol.act(env, out)?;
                    noise.apply(out);
                    if let Some(t) = &mut tracer {
                        t.record(env, out)?;
                    }
                    Ok(())
                },
            )?;
            if let (Some(t), Some(path)) = (&tracer, &trace) {
                t.write_csv(path, &records)?;
            }
            let s = EvalSummary::from_records(&records);
            if json {
                println!("{}", serde_json::to_string(&s)?);
            } else {
                let grips = s.gripped_share.map_or(String::new(), |g| {
                    format!(" ({:.1}% of them gripped)", 100.0 * g)
                });
                println!(
                    "policy {policy}: {} episodes, success {:.1}%{grips}, toppled {:.1}%, mean return {:.3}, mean steps {:.2} ({:.1} s)",
                    s.episodes,
                    100.0 * s.success_rate,
                    100.0 * s.topple_rate,
                    s.mean_return,
                    s.mean_steps,
                    t0.elapsed().as_secs_f64()
                );
            }
        }
        Cmd::Rollout {
            common,
            device,
            envs,
            actions,
            out,
            obs_mode,
            state_time,
        } => {
            use lagrasp::vector_env::{ObsMode, PixelVecEnv};
            let mode = ObsMode::from_name(&obs_mode, state_time)?;
            let scene = SceneSpec::load_or_default(common.scene.as_deref())?;
            let actions = lagrasp::vector_env::read_actions(&actions, envs.max(1))?;
            let device = match mode {
                ObsMode::Rgb => device.resolve()?,
                ObsMode::State(_) => ComputeDevice::Cpu,
            };
            let mut env = PixelVecEnv::with_obs_mode(
                &scene,
                envs,
                common.seed,
                common.threads,
                device,
                mode,
            )?;
            let sum = lagrasp::vector_env::rollout(&mut env, &actions, &out)?;
            println!("{}", serde_json::to_string(&sum)?);
        }
        Cmd::Bench {
            what,
            scene,
            envs,
            threads,
            seconds,
            seed,
            json,
            nodes,
            batch,
            frame_pool,
            from,
            observation,
            schedule,
            device,
        } => {
            use lagrasp::world_model::bench as wmb;
            let scene = SceneSpec::load_or_default(scene.as_deref())?;
            // Only `local-models` honours --device (the render benches name their path).
            let dev = match what {
                BenchKind::LocalModels | BenchKind::Learner | BenchKind::Train => {
                    device.resolve()?
                }
                _ => ComputeDevice::Cpu,
            };
            let threads = match what {
                BenchKind::Itm | BenchKind::RenderGpu | BenchKind::Learner => vec![1],
                BenchKind::LocalModels if dev.is_gpu() => vec![1],
                _ => threads,
            };
            for t in threads {
                let t = threads_or_all(t);
                let vs = match what {
                    BenchKind::Physics => {
                        let sch = match schedule {
                            ScheduleArg::Stealing => lagrasp::sim::Schedule::Stealing,
                            ScheduleArg::Pinned => lagrasp::sim::Schedule::Pinned,
                        };
                        vec![lagrasp::bench::physics(&scene, envs, t, seconds, seed, sch)]
                    }
                    BenchKind::Env => vec![lagrasp::bench::env(&scene, envs, t, seconds, seed)],
                    BenchKind::FmaPeak => vec![lagrasp::bench::fma_peak(t, seconds)],
                    BenchKind::RenderCpu => {
                        vec![lagrasp::bench::render_cpu(&scene, envs, t, seconds, seed)]
                    }
                    BenchKind::LocalModels => match &dev {
                        ComputeDevice::Gpu(ctx) => vec![wmb::local_models_eval_gpu(
                            ctx.clone(),
                            nodes,
                            batch,
                            seconds,
                            seed,
                        )],
                        ComputeDevice::Cpu => vec![
                            wmb::local_models_eval(nodes, batch, t, seconds, seed),
                            wmb::local_models_train(nodes, t, seconds, seed),
                        ],
                    },
                    BenchKind::Itm => vec![wmb::itm_nearest(nodes, seconds, seed)],
                    BenchKind::Learner => {
                        lagrasp::bench::learner(&scene, &dev, 64, seconds, seed, frame_pool)?
                            .into_iter()
                            .map(Ok)
                            .collect()
                    }
                    BenchKind::Train => {
                        // Under `state`, the state preset's config (its e_max is in the state's
                        // units); the paper's defaults otherwise.
                        let base = match observation {
                            lagrasp::config::Observation::State => {
                                lagrasp::reproduce::state_config()
                            }
                            lagrasp::config::Observation::Pixels => Default::default(),
                        };
                        let cfg = lagrasp::config::TrainConfig {
                            envs,
                            seed,
                            threads: t,
                            ..base
                        };
                        vec![lagrasp::bench::train(
                            &scene,
                            &dev,
                            cfg,
                            seconds,
                            from.as_deref(),
                        )]
                    }
                    BenchKind::RenderGpu => {
                        let ctx = lagrasp::gpu::GpuContext::shared(true)?;
                        if ctx.is_software() {
                            eprintln!(
                                "bench render-gpu: `{}` is a software adapter: correctness, not speed",
                                ctx.info.name
                            );
                        }
                        lagrasp::bench::render_gpu(&scene, ctx, envs, seconds, seed)?
                            .into_iter()
                            .map(Ok)
                            .collect()
                    }
                };
                for v in vs {
                    let v = v.context("benchmark failed")?;
                    if json {
                        println!("{v}");
                    } else {
                        println!("{}", serde_json::to_string_pretty(&v)?);
                    }
                }
            }
        }
    }
    Ok(())
}

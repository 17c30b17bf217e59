//! Resident memory of bare wgpu submissions on the shared device (issue 19's bisection of the
//! GPU path's growth on lavapipe): loops one kind of submission for SECONDS, each followed by a
//! blocking poll, and prints the RSS every 5 s, so a growth can be pinned to a wgpu call with
//! nothing of lagrasp's pipelines in it.
//!
//!   cargo run --release --example gpu_submit_memory -- KIND SECONDS
//!
//! KIND: `empty` (submit an empty command buffer), `write` (queue.write_buffer of 1 KiB, then
//! an empty submit), `dispatch` (one dispatch of a trivial compute shader of 64 invocations),
//! `wg256` (the same with 256 invocations per workgroup, as shaders/render.wgsl), `barrier256`
//! (256 invocations, workgroup memory and a `workgroupBarrier`, as render.wgsl), `readback` (a
//! copy into a MAP_READ buffer, mapped and unmapped); `renderer` (lagrasp's `GpuRenderer::render`
//! of one environment), `render-shader` (shaders/render.wgsl's pipeline built here, its buffers
//! written once, then only dispatches), `render-shader-write` (the same with the params and
//! primitives written before every dispatch, as `GpuRenderer::render` does).

use anyhow::{bail, Result};
use std::time::Instant;

fn rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1).and_then(|v| v.parse().ok()))
        })
        .unwrap_or(0)
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let kind = args.get(1).map_or("empty", String::as_str).to_string();
    let seconds: f64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(60.0);
    let ctx = lagrasp::gpu::GpuContext::shared(true)?;
    let (device, queue) = (&ctx.device, &ctx.queue);
    let storage = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("storage"),
        size: 1024,
        usage: wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_DST
            | wgpu::BufferUsages::COPY_SRC,
        mapped_at_creation: false,
    });
    let staging = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("staging"),
        size: 1024,
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let (pipeline, layout) = ctx.compute_pipeline(
        "trivial",
        "@group(0) @binding(0) var<storage, read_write> a: array<u32>;\n\
         @compute @workgroup_size(64) fn main(@builtin(global_invocation_id) i: vec3<u32>) {\n\
           a[i.x] = a[i.x] + 1u;\n}",
        &[wgpu::BufferBindingType::Storage { read_only: false }],
    );
    let bg = ctx.bind_group("trivial", &layout, &[&storage]);
    let (wg256, layout256) = ctx.compute_pipeline(
        "wg256",
        "@group(0) @binding(0) var<storage, read_write> a: array<u32>;\n\
         @compute @workgroup_size(256) fn main(@builtin(local_invocation_index) i: u32) {\n\
           a[i] = a[i] + 1u;\n}",
        &[wgpu::BufferBindingType::Storage { read_only: false }],
    );
    let bg256 = ctx.bind_group("wg256", &layout256, &[&storage]);
    let (barrier, layout_b) = ctx.compute_pipeline(
        "barrier256",
        "@group(0) @binding(0) var<storage, read_write> a: array<u32>;\n\
         var<workgroup> s: array<u32, 256>;\n\
         @compute @workgroup_size(256) fn main(@builtin(local_invocation_index) i: u32) {\n\
           s[i] = a[i];\n  workgroupBarrier();\n  a[i] = s[255u - i] + 1u;\n}",
        &[wgpu::BufferBindingType::Storage { read_only: false }],
    );
    let bg_b = ctx.bind_group("barrier256", &layout_b, &[&storage]);
    let data = vec![1u8; 1024];
    // shaders/render.wgsl on one environment of the default scene, as GpuRenderer binds it.
    let scene = lagrasp::scene::SceneSpec::default_scene();
    let env = lagrasp::sim::VecEnv::new(&scene, 1, 1, 1)?;
    let (prims, per) = (env.primitives(), env.primitives_per_env());
    let mut renderer = lagrasp::render::gpu::GpuRenderer::new(ctx.clone(), &scene)?;
    use wgpu::util::DeviceExt;
    let usage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST;
    let b = |label: &str, bytes: &[u8], usage| {
        device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(label),
            contents: bytes,
            usage,
        })
    };
    // Params: eye, n_envs = 1, light_dir, per_env, background, ambient, diffuse, pads (64 B).
    let mut params = [0u32; 16];
    params[3] = 1;
    params[7] = per as u32;
    params[6] = 1f32.to_bits();
    params[11] = 0.3f32.to_bits();
    params[12] = 0.7f32.to_bits();
    let params_buf = b(
        "params",
        bytemuck::cast_slice(&params),
        wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
    );
    let prims_buf = b("prims", bytemuck::cast_slice(prims), usage);
    let dirs = vec![0.5f32; 64 * 32 * 4];
    let dirs_buf = b("dirs", bytemuck::cast_slice(&dirs), usage);
    let frames_buf = b("frames", &vec![0u8; 3 * 64 * 32], usage);
    // The shader, or a variant of it for the bisection (KIND suffix `-noindex`: the box normal without a dynamically indexed local vector; `-noreturn`: without the
    // early return of workgroups past N; `-nobarrier`: without the workgroupBarrier).
    let mut wgsl = include_str!("../shaders/render.wgsl").to_string();
    // Any further textual edit for the bisection: SHADER_SUB="from=>to@@from=>to".
    for sub in std::env::var("SHADER_SUB").unwrap_or_default().split("@@") {
        if let Some((from, to)) = sub.split_once("=>") {
            anyhow::ensure!(
                wgsl.contains(from),
                "SHADER_SUB: `{from}` is not in the shader"
            );
            wgsl = wgsl.replace(from, to);
        }
    }
    if kind.contains("-noindex") {
        wgsl = wgsl.replace(
            "var n = vec3<f32>(0.0);\n    n[axis] = sgn;",
            "let n = vec3<f32>(select(0.0, sgn, axis == 0u), select(0.0, sgn, axis == 1u), select(0.0, sgn, axis == 2u));",
        );
    }
    if kind.ends_with("-noreturn") {
        wgsl = wgsl.replace("if env >= params.n_envs {\n        return;\n    }", "");
    }
    if kind.ends_with("-nobarrier") {
        wgsl = wgsl.replace("workgroupBarrier();", "");
    }
    let (render, layout_r) = ctx.compute_pipeline(
        "render",
        &wgsl,
        &[
            wgpu::BufferBindingType::Uniform,
            wgpu::BufferBindingType::Storage { read_only: true },
            wgpu::BufferBindingType::Storage { read_only: true },
            wgpu::BufferBindingType::Storage { read_only: false },
        ],
    );
    let bg_r = ctx.bind_group(
        "render",
        &layout_r,
        &[&params_buf, &prims_buf, &dirs_buf, &frames_buf],
    );
    let (t0, mut next, mut n) = (Instant::now(), 0.0, 0u64);
    println!("kind,seconds,submissions,rss_kib");
    while t0.elapsed().as_secs_f64() < seconds {
        match kind.as_str() {
            "empty" => {
                let enc = device.create_command_encoder(&Default::default());
                queue.submit([enc.finish()]);
                ctx.wait()?;
            }
            "write" => {
                queue.write_buffer(&storage, 0, &data);
                let enc = device.create_command_encoder(&Default::default());
                queue.submit([enc.finish()]);
                ctx.wait()?;
            }
            "dispatch" => {
                ctx.dispatch("trivial", &pipeline, &bg, (4, 1), |_| {});
                ctx.wait()?;
            }
            "wg256" => {
                ctx.dispatch("wg256", &wg256, &bg256, (1, 1), |_| {});
                ctx.wait()?;
            }
            "barrier256" => {
                ctx.dispatch("barrier256", &barrier, &bg_b, (1, 1), |_| {});
                ctx.wait()?;
            }
            "renderer" => {
                renderer.render(prims, per)?;
                ctx.wait()?;
            }
            "render-shader" | "render-shader-noreturn" | "render-shader-nobarrier"
            | "render-shader-noindex" => {
                ctx.dispatch("render", &render, &bg_r, (2, 1), |_| {});
                ctx.wait()?;
            }
            "render-shader-write" => {
                queue.write_buffer(&params_buf, 0, bytemuck::cast_slice(&params));
                queue.write_buffer(&prims_buf, 0, bytemuck::cast_slice(prims));
                ctx.dispatch("render", &render, &bg_r, (2, 1), |_| {});
                ctx.wait()?;
            }
            "readback" => {
                let mut enc = device.create_command_encoder(&Default::default());
                enc.copy_buffer_to_buffer(&storage, 0, &staging, 0, 1024);
                queue.submit([enc.finish()]);
                ctx.read_mapped(&staging, 1024, |_| {})?;
            }
            other => bail!("unknown KIND {other}: empty, write, dispatch, wg256, barrier256, readback, renderer, render-shader or render-shader-write"),
        }
        n += 1;
        let t = t0.elapsed().as_secs_f64();
        if t >= next {
            println!("{kind},{t:.0},{n},{}", rss_kib());
            next += 5.0;
        }
    }
    println!("{kind},{:.0},{n},{}", t0.elapsed().as_secs_f64(), rss_kib());
    Ok(())
}

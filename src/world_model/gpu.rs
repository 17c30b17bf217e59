//! The GPU twin of [`LocalModels::evaluate_into`]: host side of `shaders/local_models.wgsl`.
//!
//! The `[slots, STRIDE]` parameter array lives in one storage buffer on the shared
//! [`GpuContext`]; [`GpuLocalModels::sync`] re-uploads only the rows that changed since the last
//! call (`LocalModels::take_dirty`), and grows the buffer when the map has grown. A batch of
//! queries (φ, a, node) is evaluated in one dispatch, one invocation per query.

use std::sync::Arc;

use anyhow::{ensure, Context, Result};
use bytemuck::{Pod, Zeroable};

use super::itm::NodeId;
use super::local_models::{LocalModels, Query, OUT, STRIDE};
use crate::gpu::GpuContext;

const WORKGROUP: u64 = 64;

/// The shader's `Params` uniform.
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Params {
    n_queries: u32,
    slots: u32,
    _pad: [u32; 2],
}

/// The device limits the evaluator needs (all within `Limits::default()`).
pub const REQUIRED_LIMITS: [(&str, u64); 3] = [
    ("max_storage_buffers_per_shader_stage", 3),
    ("max_compute_invocations_per_workgroup", WORKGROUP),
    ("max_compute_workgroup_size_x", WORKGROUP),
];

/// A growable storage buffer.
struct Grow {
    buf: Option<wgpu::Buffer>,
    usage: wgpu::BufferUsages,
    label: &'static str,
}

impl Grow {
    fn new(label: &'static str, usage: wgpu::BufferUsages) -> Self {
        Self {
            buf: None,
            usage,
            label,
        }
    }

    /// Makes the buffer hold at least `bytes`; true if it was (re)created.
    fn ensure(&mut self, ctx: &GpuContext, bytes: u64) -> Result<bool> {
        if self.buf.as_ref().is_some_and(|b| b.size() >= bytes) {
            return Ok(false);
        }
        let size = bytes.max(256).next_power_of_two();
        ctx.require(&[
            ("max_storage_buffer_binding_size", size),
            ("max_buffer_size", size),
        ])
        .with_context(|| format!("the local-model buffer `{}` does not fit", self.label))?;
        self.buf = Some(ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(self.label),
            size,
            usage: self.usage,
            mapped_at_creation: false,
        }));
        Ok(true)
    }

    fn get(&self) -> &wgpu::Buffer {
        self.buf.as_ref().expect("sized before use")
    }
}

/// Evaluates all local models on the GPU.
pub struct GpuLocalModels {
    ctx: Arc<GpuContext>,
    pipeline: wgpu::ComputePipeline,
    layout: wgpu::BindGroupLayout,
    uniform: wgpu::Buffer,
    weights: Grow,
    queries: Grow,
    out: Grow,
    readback: Grow,
    bind_group: Option<wgpu::BindGroup>,
    /// Slots uploaded (rows of `weights` that are valid).
    slots: usize,
}

impl GpuLocalModels {
    pub fn new(ctx: Arc<GpuContext>) -> Result<Self> {
        ctx.require(&REQUIRED_LIMITS)
            .context("the GPU local-model evaluator cannot run on this adapter")?;
        use wgpu::BufferBindingType as B;
        let storage = |read_only| B::Storage { read_only };
        let (pipeline, layout) = ctx.compute_pipeline(
            "local models",
            include_str!("../../shaders/local_models.wgsl"),
            &[B::Uniform, storage(true), storage(true), storage(false)],
        );
        let uniform = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("local models params"),
            size: std::mem::size_of::<Params>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        use wgpu::BufferUsages as U;
        Ok(Self {
            ctx,
            pipeline,
            layout,
            uniform,
            weights: Grow::new("local model weights", U::STORAGE | U::COPY_DST),
            queries: Grow::new("local model queries", U::STORAGE | U::COPY_DST),
            out: Grow::new("local model outputs", U::STORAGE | U::COPY_SRC),
            readback: Grow::new("local model readback", U::MAP_READ | U::COPY_DST),
            bind_group: None,
            slots: 0,
        })
    }

    /// Brings the GPU copy of the parameters up to date: every row when the buffer had to grow
    /// (or nothing was uploaded yet), else only the `dirty` slots.
    pub fn sync(&mut self, models: &LocalModels, dirty: &[NodeId]) -> Result<()> {
        let slots = models.slots();
        let bytes = (slots.max(1) * STRIDE * 4) as u64;
        let grew = self.weights.ensure(&self.ctx, bytes)?;
        if grew {
            self.bind_group = None;
        }
        let q = &self.ctx.queue;
        if grew || self.slots == 0 {
            q.write_buffer(self.weights.get(), 0, bytemuck::cast_slice(models.params()));
        } else {
            // Rows new since the last sync, then the changed ones.
            if slots > self.slots {
                let from = self.slots * STRIDE;
                q.write_buffer(
                    self.weights.get(),
                    (from * 4) as u64,
                    bytemuck::cast_slice(&models.params()[from..]),
                );
            }
            for &s in dirty {
                if (s as usize) < slots {
                    q.write_buffer(
                        self.weights.get(),
                        (s as usize * STRIDE * 4) as u64,
                        bytemuck::cast_slice(models.slot_params(s)),
                    );
                }
            }
        }
        self.slots = slots;
        Ok(())
    }

    /// Evaluates every query in one dispatch: `out[i]` = [φ̂ (16), r̂] under its node's model,
    /// with the parameters of the latest [`Self::sync`].
    pub fn evaluate_into(&mut self, queries: &[Query], out: &mut Vec<[f32; OUT]>) -> Result<()> {
        out.clear();
        if queries.is_empty() {
            return Ok(());
        }
        ensure!(
            self.slots > 0,
            "sync the local models before evaluating them"
        );
        ensure!(
            queries.iter().all(|q| (q.node as usize) < self.slots),
            "a query names a slot beyond the {} synced slots",
            self.slots
        );
        let n = queries.len();
        let (qb, ob) = (std::mem::size_of_val(queries) as u64, (n * OUT * 4) as u64);
        let mut grew = self.queries.ensure(&self.ctx, qb)?;
        grew |= self.out.ensure(&self.ctx, ob)?;
        self.readback.ensure(&self.ctx, ob)?;
        if grew || self.bind_group.is_none() {
            self.bind_group = Some(self.ctx.bind_group(
                "local models",
                &self.layout,
                &[
                    &self.uniform,
                    self.weights.get(),
                    self.queries.get(),
                    self.out.get(),
                ],
            ));
        }
        let q = &self.ctx.queue;
        let p = Params {
            n_queries: n as u32,
            slots: self.slots as u32,
            _pad: [0; 2],
        };
        q.write_buffer(&self.uniform, 0, bytemuck::bytes_of(&p));
        q.write_buffer(self.queries.get(), 0, bytemuck::cast_slice(queries));
        let grid = self.ctx.grid((n as u64).div_ceil(WORKGROUP))?;
        let (res, staging) = (self.out.get(), self.readback.get());
        let bg = self.bind_group.as_ref().expect("bound above");
        self.ctx
            .dispatch("local models", &self.pipeline, bg, grid, |enc| {
                enc.copy_buffer_to_buffer(res, 0, staging, 0, ob)
            });
        self.ctx
            .read_mapped(staging, ob, |bytes| {
                let vals: &[f32] = bytemuck::cast_slice(bytes);
                out.extend(vals.chunks_exact(OUT).map(|c| {
                    let mut r = [0.0; OUT];
                    r.copy_from_slice(c);
                    r
                }));
            })
            .context("cannot read the local-model outputs back")?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_portable_limits_suffice() {
        crate::gpu::check_limits(&wgpu::Limits::default(), &REQUIRED_LIMITS).unwrap();
        assert_eq!(std::mem::size_of::<Query>(), 80);
    }
}

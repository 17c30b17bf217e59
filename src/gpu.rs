//! The one GPU context of the program, and the choice between the GPU and the CPU path.
//!
//! A headless wgpu context (no window, no surface) is created at most once per process
//! ([`GpuContext::shared`]) and handed to everything that runs on the GPU: the batch renderer
//! (`render::gpu`), the local-model evaluator, and burn's wgpu backend (the learner gets the
//! same instance, adapter, device and queue through burn's `WgpuSetup`; see
//! [`GpuContext::burn_setup`]). One device, one queue.
//!
//! Device choice (`--device`, `LAGRASP_DEVICE`):
//! - `auto`: a hardware adapter if there is one, else the CPU path (said once on stderr);
//! - `gpu`: an adapter is required; a software adapter (Mesa's llvmpipe/lavapipe,
//!   `DeviceType::Cpu`) only with `--allow-software-adapter`, since it is slower than our CPU path;
//! - `cpu`: no wgpu at all.

use std::fmt;
use std::str::FromStr;
use std::sync::{Arc, Mutex, OnceLock};

use anyhow::{anyhow, bail, Result};

/// `--device`: which path computes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum DeviceChoice {
    /// A hardware adapter if present, else the CPU.
    #[default]
    Auto,
    /// The CPU path; wgpu is never touched.
    Cpu,
    /// A wgpu adapter, required.
    Gpu,
}

impl FromStr for DeviceChoice {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim().to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "cpu" => Ok(Self::Cpu),
            "gpu" => Ok(Self::Gpu),
            other => bail!("unknown device `{other}`: expected one of auto, cpu, gpu"),
        }
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Auto => "auto",
            Self::Cpu => "cpu",
            Self::Gpu => "gpu",
        })
    }
}

/// Where the computation runs, once the choice is resolved.
#[derive(Clone)]
pub enum ComputeDevice {
    Cpu,
    Gpu(Arc<GpuContext>),
}

impl ComputeDevice {
    /// Resolves a device choice: creates (or reuses) the shared GPU context when one is needed.
    pub fn resolve(choice: DeviceChoice, allow_software: bool) -> Result<Self> {
        match choice {
            DeviceChoice::Cpu => Ok(Self::Cpu),
            DeviceChoice::Gpu => Ok(Self::Gpu(GpuContext::shared(allow_software)?)),
            DeviceChoice::Auto => {
                let adapters = list_adapters();
                if adapters.iter().any(|a| a.is_hardware()) {
                    Ok(Self::Gpu(GpuContext::shared(false)?))
                } else {
                    static SAID: OnceLock<()> = OnceLock::new();
                    SAID.get_or_init(|| {
                        let why = if adapters.is_empty() {
                            "no GPU adapter found".to_string()
                        } else {
                            format!(
                                "only software adapters found ({})",
                                adapters
                                    .iter()
                                    .map(|a| format!("{} on {}", a.name, a.backend))
                                    .collect::<Vec<_>>()
                                    .join(", ")
                            )
                        };
                        eprintln!("lagrasp: --device auto: {why}; using the CPU path");
                    });
                    Ok(Self::Cpu)
                }
            }
        }
    }

    pub fn is_gpu(&self) -> bool {
        matches!(self, Self::Gpu(_))
    }

    /// burn's device for this choice: `flex` (pure-Rust CPU) or burn's wgpu backend on the shared
    /// GPU context.
    pub fn burn_device(&self) -> Result<burn::tensor::Device> {
        match self {
            Self::Cpu => Ok(burn::tensor::Device::flex()),
            Self::Gpu(ctx) => ctx.burn_device(),
        }
    }

    /// `cpu`, or the adapter's name.
    pub fn describe(&self) -> String {
        match self {
            Self::Cpu => "cpu".into(),
            Self::Gpu(c) => format!("gpu ({}, {:?})", c.info.name, c.info.backend),
        }
    }
}

/// What `lagrasp devices` prints about one adapter.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AdapterSummary {
    pub name: String,
    pub device_type: String,
    pub backend: String,
    pub driver: String,
    pub max_storage_buffers_per_shader_stage: u32,
    pub max_compute_invocations_per_workgroup: u32,
    pub max_compute_workgroups_per_dimension: u32,
    pub max_storage_buffer_binding_size: u64,
    pub max_buffer_size: u64,
    software: bool,
}

impl AdapterSummary {
    fn new(a: &wgpu::Adapter) -> Self {
        let (info, l) = (a.get_info(), a.limits());
        Self {
            software: info.device_type == wgpu::DeviceType::Cpu,
            name: info.name,
            device_type: format!("{:?}", info.device_type),
            backend: format!("{:?}", info.backend),
            driver: format!("{} {}", info.driver, info.driver_info),
            max_storage_buffers_per_shader_stage: l.max_storage_buffers_per_shader_stage,
            max_compute_invocations_per_workgroup: l.max_compute_invocations_per_workgroup,
            max_compute_workgroups_per_dimension: l.max_compute_workgroups_per_dimension,
            max_storage_buffer_binding_size: l.max_storage_buffer_binding_size,
            max_buffer_size: l.max_buffer_size,
        }
    }

    /// A real GPU (not a CPU-emulated adapter such as llvmpipe).
    pub fn is_hardware(&self) -> bool {
        !self.software
    }
}

/// Mesa's Vulkan device-select layer (`VK_LAYER_MESA_device_select`, an implicit layer of
/// `mesa-vulkan-drivers`) asks the Wayland and X11 servers which GPU drives the display while
/// the adapters are enumerated. On a machine without a display server its Wayland probe
/// (`wl_display_connect`) prints `error: XDG_RUNTIME_DIR is invalid or not set in the
/// environment.` to stderr, once per enumeration (Debian 12's Mesa 22.3), though nothing is
/// wrong. Where no display server can be reached (no `DISPLAY`, no `WAYLAND_SOCKET` and no
/// `XDG_RUNTIME_DIR` directory) the layer has nothing to ask, so it is turned off with its own
/// switch `NODEVICE_SELECT=1`, unless the user set `NODEVICE_SELECT` or chose a device with
/// `MESA_VK_DEVICE_SELECT`. The adapter is then chosen by [`rank`] as everywhere else.
///
/// Call it before any thread starts (`main` does), since it sets a process environment
/// variable; returns whether it did.
pub fn quiet_headless_device_select() -> bool {
    let off = device_select_needless(|k| std::env::var_os(k));
    if off {
        std::env::set_var("NODEVICE_SELECT", "1");
    }
    off
}

/// [`quiet_headless_device_select`]'s rule, on the environment `var` gives.
fn device_select_needless(var: impl Fn(&str) -> Option<std::ffi::OsString>) -> bool {
    let set = |k: &str| var(k).filter(|v| !v.is_empty());
    let runtime_dir = set("XDG_RUNTIME_DIR")
        .map(std::path::PathBuf::from)
        .is_some_and(|d| d.is_absolute() && d.is_dir());
    let headless = set("DISPLAY").is_none() && set("WAYLAND_SOCKET").is_none() && !runtime_dir;
    let user_chose = set("NODEVICE_SELECT").is_some() || set("MESA_VK_DEVICE_SELECT").is_some();
    headless && !user_chose
}

fn instance() -> wgpu::Instance {
    wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env())
}

/// Every adapter wgpu finds on this machine (all backends).
pub fn list_adapters() -> Vec<AdapterSummary> {
    pollster::block_on(instance().enumerate_adapters(wgpu::Backends::all()))
        .iter()
        .map(AdapterSummary::new)
        .collect()
}

/// Ranks adapters: discrete > integrated > virtual > other > software.
fn rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 4,
        wgpu::DeviceType::IntegratedGpu => 3,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 1,
        wgpu::DeviceType::Cpu => 0,
    }
}

/// The program's one wgpu device and queue.
pub struct GpuContext {
    pub instance: wgpu::Instance,
    pub adapter: wgpu::Adapter,
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    /// burn's device on this context, registered once (`burn_device`).
    burn: OnceLock<Result<burn::tensor::Device, String>>,
}

impl fmt::Debug for GpuContext {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "GpuContext({}, {:?})", self.info.name, self.info.backend)
    }
}

impl GpuContext {
    /// The process-wide context, created on first use. The first call decides whether a software
    /// adapter is acceptable; a later call that refuses software adapters gets an error if the
    /// context lives on one. (Lavapipe also leaks when many devices are made in one process:
    /// one device per process is the rule; STACK.md.)
    pub fn shared(allow_software: bool) -> Result<Arc<Self>> {
        static CTX: Mutex<Option<Arc<GpuContext>>> = Mutex::new(None);
        let mut slot = CTX
            .lock()
            .map_err(|_| anyhow!("GPU context lock poisoned"))?;
        if let Some(c) = slot.as_ref() {
            if c.is_software() && !allow_software {
                bail!(
                    "the GPU context runs on the software adapter `{}`; pass \
                     --allow-software-adapter to use it",
                    c.info.name
                );
            }
            return Ok(c.clone());
        }
        let c = Arc::new(Self::create(allow_software)?);
        *slot = Some(c.clone());
        Ok(c)
    }

    fn create(allow_software: bool) -> Result<Self> {
        let instance = instance();
        let mut adapters = pollster::block_on(instance.enumerate_adapters(wgpu::Backends::all()));
        if adapters.is_empty() {
            bail!(
                "--device gpu: no GPU adapter found (on Debian, `apt-get install \
                 mesa-vulkan-drivers libvulkan1` gives a software one)"
            );
        }
        adapters.sort_by_key(|a| std::cmp::Reverse(rank(a.get_info().device_type)));
        let adapter = adapters.swap_remove(0);
        let info = adapter.get_info();
        if info.device_type == wgpu::DeviceType::Cpu && !allow_software {
            bail!(
                "--device gpu: only the software adapter `{}` was found; it is slower than the \
                 CPU path, so it is used only with --allow-software-adapter",
                info.name
            );
        }
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("lagrasp"),
            required_features: requested_features(adapter.features()),
            required_limits: adapter.limits(),
            experimental_features: wgpu::ExperimentalFeatures::default(),
            memory_hints: wgpu::MemoryHints::MemoryUsage,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| anyhow!("cannot open the GPU device `{}`: {e}", info.name))?;
        Ok(Self {
            instance,
            adapter,
            device,
            queue,
            info,
            burn: OnceLock::new(),
        })
    }

    /// Whether this context runs on a CPU-emulated adapter (llvmpipe).
    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    /// Checks the limits a pipeline needs against this device; the error names the limit.
    pub fn require(&self, needs: &[(&str, u64)]) -> Result<()> {
        check_limits(&self.device.limits(), needs)
    }

    /// Blocks until all submitted work is done.
    pub fn wait(&self) -> Result<()> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| anyhow!("GPU poll failed: {e}"))?;
        Ok(())
    }

    /// A compute pipeline of `wgsl`'s `main` with one bind group: binding k of type `bindings[k]`.
    pub fn compute_pipeline(
        &self,
        label: &str,
        wgsl: &str,
        bindings: &[wgpu::BufferBindingType],
    ) -> (wgpu::ComputePipeline, wgpu::BindGroupLayout) {
        let device = &self.device;
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(label),
            source: wgpu::ShaderSource::Wgsl(wgsl.into()),
        });
        let entries: Vec<_> = bindings
            .iter()
            .enumerate()
            .map(|(k, &ty)| wgpu::BindGroupLayoutEntry {
                binding: k as u32,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty,
                    has_dynamic_offset: false,
                    min_binding_size: None,
                },
                count: None,
            })
            .collect();
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(label),
            entries: &entries,
        });
        let pl = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(label),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(label),
            layout: Some(&pl),
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        });
        (pipeline, layout)
    }

    /// A bind group of `layout` with `buffers[k]` (whole) at binding k.
    pub fn bind_group(
        &self,
        label: &str,
        layout: &wgpu::BindGroupLayout,
        buffers: &[&wgpu::Buffer],
    ) -> wgpu::BindGroup {
        let entries: Vec<_> = buffers
            .iter()
            .enumerate()
            .map(|(k, b)| wgpu::BindGroupEntry {
                binding: k as u32,
                resource: b.as_entire_binding(),
            })
            .collect();
        self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(label),
            layout,
            entries: &entries,
        })
    }

    /// The workgroup grid `(x, y)` for `groups` workgroups: x up to the per-dimension limit, the
    /// rest wrapped into y (shaders index `wg.x + wg.y * num_workgroups.x`).
    pub fn grid(&self, groups: u64) -> Result<(u32, u32)> {
        let max_dim = self.device.limits().max_compute_workgroups_per_dimension as u64;
        let gx = groups.clamp(1, max_dim);
        let gy = groups.div_ceil(gx);
        if gy > max_dim {
            bail!(
                "{groups} workgroups exceed this GPU's limit \
                 `max_compute_workgroups_per_dimension` ({max_dim}) squared"
            );
        }
        Ok((gx as u32, gy as u32))
    }

    /// Records one dispatch of `pipeline` with `bind_group` over `grid`, then `then` (e.g. a
    /// copy to a readback buffer) in the same command buffer, and submits it.
    pub fn dispatch(
        &self,
        label: &str,
        pipeline: &wgpu::ComputePipeline,
        bind_group: &wgpu::BindGroup,
        grid: (u32, u32),
        then: impl FnOnce(&mut wgpu::CommandEncoder),
    ) {
        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(label) });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(label),
                timestamp_writes: None,
            });
            pass.set_pipeline(pipeline);
            pass.set_bind_group(0, bind_group, &[]);
            pass.dispatch_workgroups(grid.0, grid.1, 1);
        }
        then(&mut enc);
        self.queue.submit([enc.finish()]);
    }

    /// Waits for the GPU, maps the first `bytes` of the MAP_READ buffer `staging` (filled by
    /// submitted work), hands them to `read`, and unmaps.
    pub fn read_mapped(
        &self,
        staging: &wgpu::Buffer,
        bytes: u64,
        read: impl FnOnce(&[u8]),
    ) -> Result<()> {
        if bytes == 0 {
            return Ok(());
        }
        let slice = staging.slice(..bytes);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.wait()?;
        rx.recv()
            .map_err(|_| anyhow!("the GPU readback was dropped"))?
            .map_err(|e| anyhow!("cannot map the GPU readback buffer: {e}"))?;
        {
            let view = slice
                .get_mapped_range()
                .map_err(|e| anyhow!("cannot read the GPU readback buffer: {e}"))?;
            read(&view);
        }
        staging.unmap();
        Ok(())
    }

    /// burn's wgpu device on this same wgpu device and queue (registered with burn once per
    /// process; later calls return a clone). Flush burn's work (`Device::flush`) before
    /// submitting our own on the shared queue.
    pub fn burn_device(&self) -> Result<burn::tensor::Device> {
        self.burn
            .get_or_init(|| {
                burn::tensor::Device::wgpu_options()
                    .setup(self.burn_setup())
                    .init()
                    .map_err(|e| {
                        format!("burn cannot use the GPU device `{}`: {e}", self.info.name)
                    })
            })
            .clone()
            .map_err(|e| anyhow!(e))
    }

    /// The pieces burn's wgpu backend takes to run on this same device and queue
    /// (`Device::wgpu_options().setup(..)`).
    pub fn burn_setup(&self) -> burn::backend::wgpu::WgpuSetup {
        burn::backend::wgpu::WgpuSetup {
            instance: self.instance.clone(),
            adapter: self.adapter.clone(),
            device: self.device.clone(),
            queue: self.queue.clone(),
            backend: self.info.backend,
        }
    }
}

/// The value of a named limit (the names of `wgpu::Limits`' fields).
fn limit_value(l: &wgpu::Limits, name: &str) -> Option<u64> {
    Some(match name {
        "max_storage_buffers_per_shader_stage" => l.max_storage_buffers_per_shader_stage as u64,
        "max_uniform_buffers_per_shader_stage" => l.max_uniform_buffers_per_shader_stage as u64,
        "max_compute_invocations_per_workgroup" => l.max_compute_invocations_per_workgroup as u64,
        "max_compute_workgroup_size_x" => l.max_compute_workgroup_size_x as u64,
        "max_compute_workgroup_size_y" => l.max_compute_workgroup_size_y as u64,
        "max_compute_workgroups_per_dimension" => l.max_compute_workgroups_per_dimension as u64,
        "max_compute_workgroup_storage_size" => l.max_compute_workgroup_storage_size as u64,
        "max_storage_buffer_binding_size" => l.max_storage_buffer_binding_size,
        "max_buffer_size" => l.max_buffer_size,
        "max_bind_groups" => l.max_bind_groups as u64,
        _ => return None,
    })
}

/// Checks `needs` (limit name, least value) against `limits`; the error names the first limit
/// that falls short.
pub fn check_limits(limits: &wgpu::Limits, needs: &[(&str, u64)]) -> Result<()> {
    for &(name, need) in needs {
        let have = limit_value(limits, name)
            .ok_or_else(|| anyhow!("internal: unknown wgpu limit `{name}`"))?;
        if have < need {
            bail!("the GPU adapter's limit `{name}` is {have}, but {need} is needed");
        }
    }
    Ok(())
}

/// The features the shared device asks for of an adapter that has `adapter`: the device burn
/// itself would request (cubecl-wgpu's `try_request_device`: every adapter feature but
/// MAPPABLE_PRIMARY_BUFFERS), less wgpu's experimental features (ray queries, mesh shaders,
/// cooperative matrices), which a device may only request behind an `unsafe` opt-in and nothing
/// here uses: requesting them fails on every adapter that has one (Mesa 25's lavapipe, most
/// recent hardware GPUs).
pub fn requested_features(adapter: wgpu::Features) -> wgpu::Features {
    adapter
        .difference(wgpu::Features::MAPPABLE_PRIMARY_BUFFERS)
        .difference(wgpu::Features::all_experimental_mask())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_select_is_turned_off_only_where_no_display_can_answer() {
        let env = |pairs: &'static [(&'static str, &'static str)]| {
            move |k: &str| {
                pairs
                    .iter()
                    .find(|p| p.0 == k)
                    .map(|p| std::ffi::OsString::from(p.1))
            }
        };
        // A headless server: no display variables, no runtime directory.
        assert!(device_select_needless(env(&[])));
        assert!(device_select_needless(env(&[("XDG_RUNTIME_DIR", "")])));
        assert!(device_select_needless(env(&[(
            "XDG_RUNTIME_DIR",
            "/no/such/dir"
        )])));
        // A runtime directory (a login) or a display: the layer has someone to ask.
        let dir = std::env::temp_dir();
        let dir: &'static str = Box::leak(dir.to_string_lossy().into_owned().into_boxed_str());
        let with_dir: &'static [(&str, &str)] = Box::leak(Box::new([("XDG_RUNTIME_DIR", dir)]));
        assert!(!device_select_needless(env(with_dir)));
        assert!(!device_select_needless(env(&[("DISPLAY", ":0")])));
        assert!(!device_select_needless(env(&[("WAYLAND_SOCKET", "3")])));
        // The user's own choice stands.
        assert!(!device_select_needless(env(&[("NODEVICE_SELECT", "0")])));
        assert!(!device_select_needless(env(&[(
            "MESA_VK_DEVICE_SELECT",
            "10de:2330"
        )])));
    }

    #[test]
    fn the_device_asks_for_no_experimental_feature() {
        let adapter = wgpu::Features::all_experimental_mask()
            | wgpu::Features::MAPPABLE_PRIMARY_BUFFERS
            | wgpu::Features::SHADER_F16
            | wgpu::Features::TIMESTAMP_QUERY;
        let asked = requested_features(adapter);
        assert!(asked
            .intersection(wgpu::Features::all_experimental_mask())
            .is_empty());
        assert!(!asked.contains(wgpu::Features::MAPPABLE_PRIMARY_BUFFERS));
        assert_eq!(
            asked,
            wgpu::Features::SHADER_F16 | wgpu::Features::TIMESTAMP_QUERY
        );
    }

    #[test]
    fn device_names_parse_and_unknown_ones_are_errors() {
        assert_eq!("auto".parse::<DeviceChoice>().unwrap(), DeviceChoice::Auto);
        assert_eq!(" GPU ".parse::<DeviceChoice>().unwrap(), DeviceChoice::Gpu);
        assert_eq!("cpu".parse::<DeviceChoice>().unwrap(), DeviceChoice::Cpu);
        let e = "cuda".parse::<DeviceChoice>().unwrap_err().to_string();
        assert!(e.contains("cuda") && e.contains("auto, cpu, gpu"), "{e}");
    }

    #[test]
    fn a_missing_limit_is_named() {
        let l = wgpu::Limits {
            max_storage_buffers_per_shader_stage: 2,
            ..wgpu::Limits::default()
        };
        check_limits(&l, &[("max_compute_invocations_per_workgroup", 256)]).unwrap();
        let e = check_limits(&l, &[("max_storage_buffers_per_shader_stage", 3)])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("max_storage_buffers_per_shader_stage") && e.contains('2'),
            "{e}"
        );
    }

    #[test]
    fn hardware_adapters_rank_above_software() {
        assert!(rank(wgpu::DeviceType::DiscreteGpu) > rank(wgpu::DeviceType::IntegratedGpu));
        assert!(rank(wgpu::DeviceType::Other) > rank(wgpu::DeviceType::Cpu));
    }
}

//! `lagrasp._native`: the extension module under the Python package `lagrasp`.
//!
//! It holds one [`PixelVecEnv`] (the library's, shared with `lagrasp rollout` and
//! `lagrasp bench env`), in one of its observation modes (`rgb`: frames, `state`: the world's
//! state, `lagrasp::sim::state`), and copies what each step returns into numpy arrays; the Gymnasium
//! `VectorEnv` around it (`lagrasp/__init__.py`) builds the spaces and the info dicts. Nothing
//! of the world is computed here. Errors of the library (a scene field out of range, a missing
//! file, an action that is not finite) become `ValueError`s, a device that cannot be had a
//! `RuntimeError`; the physics and rendering run with the GIL released.

use lagrasp::gpu::{ComputeDevice, DeviceChoice};
use std::borrow::Cow;

use lagrasp::render::{FRAME_H, FRAME_W};
use lagrasp::scene::SceneSpec;
use lagrasp::sim::state::{StateObs, STATE_DIM};
use lagrasp::vector_env::{ObsMode, PixelVecEnv};
use numpy::{PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};

fn value_error(e: anyhow::Error) -> PyErr {
    PyValueError::new_err(format!("{e:#}"))
}

/// N grasp worlds in lockstep with their camera (`lagrasp::vector_env::PixelVecEnv`).
#[pyclass(module = "lagrasp._native")]
struct NativeVecEnv {
    env: PixelVecEnv,
}

/// `[n, 3, 32, 64]` u8 numpy array of `frames` (one copy).
fn frames_array<'py>(py: Python<'py>, frames: &[u8], n: usize) -> PyResult<Bound<'py, PyAny>> {
    Ok(PyArray1::from_slice(py, frames)
        .reshape([n, 3, FRAME_H, FRAME_W])?
        .into_any())
}

/// `[n, 16]` f32 numpy array of `states` (one copy).
fn states_array<'py>(py: Python<'py>, states: &[StateObs]) -> PyResult<Bound<'py, PyAny>> {
    Ok(PyArray1::from_slice(py, states.as_flattened())
        .reshape([states.len(), STATE_DIM])?
        .into_any())
}

/// The current observations of `env`: `[N, 3, 32, 64]` u8 frames, or `[N, 16]` f32 states.
fn obs_array<'py>(py: Python<'py>, env: &PixelVecEnv) -> PyResult<Bound<'py, PyAny>> {
    match env.obs_mode() {
        ObsMode::Rgb => frames_array(py, env.frames(), env.len()),
        ObsMode::State(_) => states_array(py, env.states()),
    }
}

/// The final observations of the latest step, shaped as [`obs_array`]'s (meaningful at the rows
/// of the episodes that ended in it).
fn final_obs_array<'py>(py: Python<'py>, env: &PixelVecEnv) -> PyResult<Bound<'py, PyAny>> {
    match env.obs_mode() {
        ObsMode::Rgb => frames_array(py, env.final_frames(), env.len()),
        ObsMode::State(_) => states_array(py, env.final_states()),
    }
}

#[pymethods]
impl NativeVecEnv {
    #[new]
    /// `obs_mode`: `rgb` (frames) or `state` (the world's state; nothing is rendered and
    /// `device` is checked but not opened); `state_time`: the state's entry 7 is t / T.
    #[pyo3(signature = (num_envs, scene=None, seed=0, device="auto", threads=0, allow_software_adapter=false, obs_mode="rgb", state_time=true))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        num_envs: usize,
        scene: Option<std::path::PathBuf>,
        seed: u64,
        device: &str,
        threads: usize,
        allow_software_adapter: bool,
        obs_mode: &str,
        state_time: bool,
    ) -> PyResult<Self> {
        let mode = ObsMode::from_name(obs_mode, state_time).map_err(value_error)?;
        let spec = SceneSpec::load_or_default(scene.as_deref()).map_err(value_error)?;
        let choice: DeviceChoice = device.parse().map_err(value_error)?;
        let device = match mode {
            ObsMode::Rgb => ComputeDevice::resolve(choice, allow_software_adapter)
                .map_err(|e| PyRuntimeError::new_err(format!("device `{device}`: {e:#}")))?,
            ObsMode::State(_) => ComputeDevice::Cpu,
        };
        let env = py
            .detach(|| PixelVecEnv::with_obs_mode(&spec, num_envs, seed, threads, device, mode))
            .map_err(value_error)?;
        Ok(Self { env })
    }

    /// `rgb` or `state`.
    #[getter]
    fn obs_mode(&self) -> &'static str {
        self.env.obs_mode().name()
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.env.len()
    }

    /// Threads of the pool that steps the physics (and renders, on the CPU).
    #[getter]
    fn threads(&self) -> usize {
        self.env.threads()
    }

    /// `cpu`, or `gpu (<adapter>, <backend>)`: where the frames are rendered.
    #[getter]
    fn device(&self) -> String {
        self.env.device().describe()
    }

    /// The scene, as TOML (what a scene file holding it would say).
    #[getter]
    fn scene_toml(&self) -> PyResult<String> {
        toml::to_string(self.env.scene()).map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }

    /// T, the episode length.
    #[getter]
    fn max_steps(&self) -> u32 {
        self.env.scene().task.max_steps
    }

    /// New episodes everywhere (with a seed: those of a new env under that master seed); returns
    /// the observations.
    #[pyo3(signature = (seed=None))]
    fn reset<'py>(&mut self, py: Python<'py>, seed: Option<u64>) -> PyResult<Bound<'py, PyAny>> {
        let env = &mut self.env;
        py.detach(|| env.reset(seed)).map_err(value_error)?;
        obs_array(py, &self.env)
    }

    /// Steps with `actions` (`[N, 2]` float32, C order); returns (obs, reward, terminated,
    /// truncated, success, toppled, final_obs): obs `[N, 3, 32, 64]` u8 (rgb) or `[N, 16]` f32
    /// (state); final_obs `None` unless an episode ended, then shaped as obs and meaningful where
    /// terminated or truncated.
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: PyReadonlyArray2<'py, f32>,
    ) -> PyResult<Bound<'py, PyTuple>> {
        let n = self.env.len();
        let shape = actions.shape();
        if shape != [n, 2] {
            return Err(PyValueError::new_err(format!(
                "actions must have shape ({n}, 2), one (a_shoulder, a_hand) per environment; \
                 got {shape:?}"
            )));
        }
        // The actions as (a_shoulder, a_hand) pairs: the array's own memory when it is C
        // contiguous (the Python wrapper makes it so), a copy otherwise.
        let acts: Cow<'_, [[f32; 2]]> = match actions.as_slice() {
            Ok(flat) => Cow::Borrowed(bytemuck::cast_slice(flat)),
            Err(_) => Cow::Owned(
                actions
                    .as_array()
                    .rows()
                    .into_iter()
                    .map(|r| [r[0], r[1]])
                    .collect(),
            ),
        };
        let env = &mut self.env;
        py.detach(|| env.step(&acts).map(|_| ()))
            .map_err(value_error)?;
        let outs = self.env.outcomes();
        let obs = obs_array(py, &self.env)?;
        let reward = PyArray1::from_iter(py, outs.iter().map(|o| f64::from(o.reward)));
        let flag = |f: fn(&lagrasp::sim::StepOutcome) -> bool| {
            PyArray1::from_iter(py, outs.iter().map(f)).into_any()
        };
        let final_obs = if outs.iter().any(|o| o.done) {
            final_obs_array(py, &self.env)?
        } else {
            py.None().into_bound(py)
        };
        PyTuple::new(
            py,
            [
                obs,
                reward.into_any(),
                flag(|o| o.terminal),
                flag(|o| o.done && !o.terminal),
                flag(|o| o.success),
                flag(|o| o.toppled),
                final_obs,
            ],
        )
    }

    /// Privileged state per environment (for scripted baselines and debugging; the paper's
    /// agent never sees it): a dict of float32 arrays, angles in degrees, positions in metres.
    fn privileged<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let p = self.env.privileged();
        let d = PyDict::new(py);
        let col =
            |f: fn(&lagrasp::sim::PrivilegedState) -> f32| PyArray1::from_iter(py, p.iter().map(f));
        d.set_item("shoulder_deg", col(|s| s.shoulder_deg))?;
        d.set_item("shoulder_target_deg", col(|s| s.shoulder_target_deg))?;
        d.set_item("glass_deg", col(|s| s.glass_deg))?;
        d.set_item("glass_tilt_deg", col(|s| s.glass_tilt_deg))?;
        let xyz = |f: fn(&lagrasp::sim::PrivilegedState) -> [f32; 3]| -> PyResult<_> {
            let v: Vec<Vec<f32>> = p.iter().map(|s| f(s).to_vec()).collect();
            PyArray2::from_vec2(py, &v).map_err(|e| PyRuntimeError::new_err(e.to_string()))
        };
        d.set_item("glass", xyz(|s| s.glass.to_array())?)?;
        d.set_item("hand_centre", xyz(|s| s.hand_centre.to_array())?)?;
        Ok(d)
    }

    /// The scripted oracle's actions (`[N, 2]` float32): turn the shoulder to the glass, then
    /// close the hand (`lagrasp::policy::scripted_action`; it reads privileged state).
    fn scripted_actions<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let v: Vec<Vec<f32>> = self
            .env
            .scripted_actions()
            .iter()
            .map(|a| a.to_vec())
            .collect();
        PyArray2::from_vec2(py, &v).map_err(|e| PyRuntimeError::new_err(e.to_string()))
    }
}

/// The names of the embedded scenes (`scene=` takes one, or a file).
#[pyfunction]
fn embedded_scenes() -> Vec<&'static str> {
    lagrasp::scene::EMBEDDED_SCENES
        .iter()
        .map(|(n, _)| *n)
        .collect()
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<NativeVecEnv>()?;
    m.add_function(wrap_pyfunction!(embedded_scenes, m)?)?;
    m.add("FRAME_SHAPE", (3usize, FRAME_H, FRAME_W))?;
    m.add("STATE_SHAPE", (STATE_DIM,))?;
    Ok(())
}

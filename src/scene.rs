//! Scene files: a TOML description of the grasp world, parsed and validated into a [`SceneSpec`].
//!
//! `scenes/nico_grasp.toml` is the default and is embedded in the binary ([`SceneSpec::default_scene`]).
//! Every field is required; unknown fields, missing fields, wrong types and out-of-range values are
//! errors that name the file and the field (e.g. `glass.radius`) and, for ranges, the allowed range.

use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

/// The embedded default scene.
pub const DEFAULT_SCENE_TOML: &str = include_str!("../scenes/nico_grasp.toml");
/// The name the embedded default scene reports in errors and logs (as [`SceneSpec::embedded`]
/// names it).
pub const DEFAULT_SCENE_NAME: &str = "scenes/nico_grasp.toml (embedded)";

/// The scenes built into the binary, by name: the default; the default with the author code's
/// 60° shoulder workspace; and that workspace calibrated to §V's exploration noise, which
/// `reproduce` runs (see each file's header).
pub const EMBEDDED_SCENES: [(&str, &str); 3] = [
    ("nico_grasp", DEFAULT_SCENE_TOML),
    (
        "nico_grasp_author",
        include_str!("../scenes/nico_grasp_author.toml"),
    ),
    (
        "nico_grasp_calibrated",
        include_str!("../scenes/nico_grasp_calibrated.toml"),
    ),
];

/// A whole scene: task rules, physics settings, bodies, camera and light.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SceneSpec {
    pub task: TaskSpec,
    pub physics: PhysicsSpec,
    pub table: TableSpec,
    pub glass: GlassSpec,
    pub arm: ArmSpec,
    pub hand: HandSpec,
    pub camera: CameraSpec,
    pub light: LightSpec,
}

/// Episode rules (§V).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TaskSpec {
    /// T: the episode length (§V: 50).
    pub max_steps: u32,
    /// r_ext on a successful grasp (§V: +10).
    pub success_reward: f32,
    /// r_ext when the glass is toppled (§V: -10).
    pub topple_reward: f32,
    /// Success threshold on the glass-to-hand centre distance after the check rotation (§V: 0.04 m).
    pub success_distance: f32,
    /// The check rotation opposite to the last shoulder move (§V: 20°).
    pub check_rotation_deg: f32,
    /// Tilt of the glass's axis from vertical past which it counts as toppled (not in the paper).
    pub topple_tilt_deg: f32,
    /// Which way the check rotation turns (§V's "in the opposite direction to that of its newly
    /// attained position" is ambiguous, so this is a field): `toward_start` (back towards where
    /// the arm came from, the episode's start angle: out of the hand's opening, so the palm
    /// cannot push the glass and only a grip carries it; every embedded scene) or
    /// `opposite_last_move` (opposite to the shoulder's last move: after a move back, the check
    /// pushes the glass ahead with the palm).
    pub check_direction: CheckDirection,
    /// What the shoulder does in a step that closes the hand (a_hand > 0; §V does not say):
    /// `move_then_close` (a_shoulder moves it, then the hand closes, as in every scene before
    /// this field) or `hold` (a_shoulder is ignored: the hand closes where it is, so the grasp
    /// is a primitive of its own and exploration noise on a_shoulder cannot jerk the hand away
    /// at the moment of closing). Absent in older scene files, which meant `move_then_close`.
    #[serde(default)]
    pub close_motion: CloseMotion,
    /// What the check must find for a grasp to succeed (§V names only the distance, so this
    /// is a field): `distance` (§V read alone: the glass-to-hand centre distance is below
    /// `success_distance` after the check) or `grip` (that, and the thumb and at least one
    /// index finger touch the glass, rapier's active contact pairs, on every physics step of
    /// the check: fingers on both sides of it carry it). Every embedded scene uses `grip`:
    /// under `distance` a palm that pushed the glass along passed the test
    /// (docs/history/2026-12-15-success-means-a-grasp.md).
    pub success_test: SuccessTest,
}

/// See [`TaskSpec::success_test`].
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum SuccessTest {
    Distance,
    Grip,
}

/// See [`TaskSpec::close_motion`].
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum CloseMotion {
    #[default]
    MoveThenClose,
    Hold,
}

/// See [`TaskSpec::check_direction`].
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum CheckDirection {
    OppositeLastMove,
    TowardStart,
}

/// Physics settings of one rapier world.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PhysicsSpec {
    /// Seconds per physics step.
    pub dt: f32,
    /// Physics steps after each action, so the motors settle.
    pub steps_per_action: u32,
    /// Physics steps to close the hand in a grasp attempt.
    pub close_steps: u32,
    /// Physics steps of the check rotation.
    pub check_steps: u32,
    /// Physics steps to open the hand and turn back after a failed check.
    pub release_steps: u32,
    /// rapier's `num_solver_iterations` (its internal substeps).
    pub solver_iterations: u32,
    /// rapier's `length_unit`: the typical size of an object, in metres.
    pub length_unit: f32,
    /// Gravity along y [m/s²].
    pub gravity: f32,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TableSpec {
    pub center: [f32; 3],
    pub half_extents: [f32; 3],
    pub friction: f32,
    pub colour: [f32; 3],
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GlassSpec {
    pub radius: f32,
    pub height: f32,
    pub mass: f32,
    pub friction: f32,
    pub colour: [f32; 3],
    /// Range of shoulder angles [deg] at which the glass centre spawns on the hand's arc.
    pub spawn_deg: [f32; 2],
    /// Uniform radial jitter of the spawn position around the arc [m].
    pub spawn_radius_jitter: f32,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ArmSpec {
    /// A point on the vertical shoulder axis, at hand height.
    pub shoulder: [f32; 3],
    /// The shoulder joint's range [deg] (§V: ±100°).
    pub limits_deg: [f32; 2],
    /// Shoulder angle at the start of each episode [deg].
    pub start_deg: f32,
    /// Shoulder move for |a_shoulder| = 1 [deg] (§V: "capped at 20 units").
    pub max_step_deg: f32,
    pub link_radius: f32,
    pub link_mass: f32,
    pub motor_stiffness: f32,
    pub motor_damping: f32,
    pub motor_max_force: f32,
    pub colour: [f32; 3],
    pub pedestal_radius: f32,
    pub pedestal_colour: [f32; 3],
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct HandSpec {
    /// Distance of the hand centre from the shoulder axis [m].
    pub reach: f32,
    pub palm_half_extents: [f32; 3],
    /// Clearance between a centred glass and the palm [m].
    pub palm_gap: f32,
    pub finger_length: f32,
    pub finger_radius: f32,
    pub finger_mass: f32,
    pub finger_friction: f32,
    /// Distance of each finger hinge from the hand centre, across the sweep [m].
    pub finger_spread: f32,
    /// Heights of the two index fingers relative to the thumb [m].
    pub index_heights: [f32; 2],
    /// Finger angle outwards when the hand is open [deg].
    pub open_deg: f32,
    /// Finger target inwards when the hand is closed [deg]; past contact, so the motor squeezes.
    pub close_deg: f32,
    pub motor_stiffness: f32,
    pub motor_damping: f32,
    pub motor_max_force: f32,
    pub palm_colour: [f32; 3],
    pub thumb_colour: [f32; 3],
    pub index_colour: [f32; 3],
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    pub eye: [f32; 3],
    pub target: [f32; 3],
    pub up: [f32; 3],
    pub fov_y_deg: f32,
    /// Frame width in pixels (§V: 64).
    pub width: u32,
    /// Frame height in pixels (§V: 32).
    pub height: u32,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LightSpec {
    /// Direction towards the light (normalised on use).
    pub direction: [f32; 3],
    pub ambient: f32,
    pub diffuse: f32,
    pub background: [f32; 3],
}

impl SceneSpec {
    /// The embedded default scene (`scenes/nico_grasp.toml`).
    pub fn default_scene() -> Self {
        // The embedded file is validated by a unit test, so this cannot fail at run time.
        Self::embedded("nico_grasp").expect("the embedded default scene is valid (tested)")
    }

    /// Loads and validates a scene file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read scene file {}", path.display()))?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    /// Saves this scene at `path` (atomically): a run folder's record of what it ran.
    pub fn save(&self, path: &Path) -> Result<()> {
        crate::checkpoint::write_atomic(path, toml::to_string(self)?.as_bytes())
    }

    /// Refuses to add runs of this scene to `folder` when the scene saved at `path` differs
    /// (nothing saved yet: accepted); `hint` says what to do instead.
    pub fn ensure_saved_matches(&self, path: &Path, folder: &Path, hint: &str) -> Result<()> {
        if path.exists() && &Self::load(path)? != self {
            bail!(
                "{} holds runs of another scene (saved in {}); {hint}",
                folder.display(),
                path.display()
            );
        }
        Ok(())
    }

    /// The embedded default, or [`Self::load_arg`] of `arg` when one is given.
    pub fn load_or_default(arg: Option<&Path>) -> Result<Self> {
        match arg {
            Some(p) => Self::load_arg(p),
            None => Ok(Self::default_scene()),
        }
    }

    /// A scene as the CLI's `--scene` and the Python package's `scene=` name it: the file at
    /// `arg`, or, where no file of that name exists, the embedded scene of that name
    /// ([`EMBEDDED_SCENES`]).
    pub fn load_arg(arg: &Path) -> Result<Self> {
        if !arg.exists() {
            if let Some(name) = arg.to_str() {
                if EMBEDDED_SCENES.iter().any(|(n, _)| *n == name) {
                    return Self::embedded(name);
                }
            }
            let names: Vec<&str> = EMBEDDED_SCENES.iter().map(|(n, _)| *n).collect();
            bail!(
                "cannot read scene file {}: no such file, and no embedded scene has that name \
                 (they are {})",
                arg.display(),
                names.join(", ")
            );
        }
        Self::load(arg)
    }

    /// One of [`EMBEDDED_SCENES`] by name (`nico_grasp`, `nico_grasp_author`,
    /// `nico_grasp_calibrated`).
    pub fn embedded(name: &str) -> Result<Self> {
        Self::from_toml_str(
            Self::embedded_toml(name)?,
            &format!("scenes/{name}.toml (embedded)"),
        )
    }

    /// The TOML text of one of [`EMBEDDED_SCENES`] by name.
    pub fn embedded_toml(name: &str) -> Result<&'static str> {
        let Some((_, text)) = EMBEDDED_SCENES.iter().find(|(n, _)| *n == name) else {
            let names: Vec<&str> = EMBEDDED_SCENES.iter().map(|(n, _)| *n).collect();
            bail!(
                "unknown embedded scene `{name}`: expected one of {}",
                names.join(", ")
            );
        };
        Ok(text)
    }

    /// Parses and validates scene TOML; `origin` names the file in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self> {
        let spec: SceneSpec = toml::from_str(text)
            .map_err(|e| anyhow::anyhow!("scene file {origin}: {}", e.to_string().trim_end()))?;
        spec.validate()
            .map_err(|e| anyhow::anyhow!("scene file {origin}: {e}"))?;
        Ok(spec)
    }

    /// Checks every value against its allowed range; the error names the field.
    pub fn validate(&self) -> Result<()> {
        let t = &self.task;
        range("task.max_steps", t.max_steps as f32, 1.0, 100_000.0)?;
        range("task.success_reward", t.success_reward, -1e6, 1e6)?;
        range("task.topple_reward", t.topple_reward, -1e6, 1e6)?;
        range("task.success_distance", t.success_distance, 1e-4, 1.0)?;
        range("task.check_rotation_deg", t.check_rotation_deg, 0.0, 90.0)?;
        range("task.topple_tilt_deg", t.topple_tilt_deg, 1.0, 90.0)?;

        let p = &self.physics;
        range("physics.dt", p.dt, 1e-4, 0.05)?;
        range(
            "physics.steps_per_action",
            p.steps_per_action as f32,
            1.0,
            1000.0,
        )?;
        range("physics.close_steps", p.close_steps as f32, 1.0, 1000.0)?;
        range("physics.check_steps", p.check_steps as f32, 1.0, 1000.0)?;
        range("physics.release_steps", p.release_steps as f32, 1.0, 1000.0)?;
        range(
            "physics.solver_iterations",
            p.solver_iterations as f32,
            1.0,
            64.0,
        )?;
        range("physics.length_unit", p.length_unit, 1e-3, 10.0)?;
        range("physics.gravity", p.gravity, -100.0, 0.0)?;

        let tb = &self.table;
        vec3_range("table.center", tb.center, -10.0, 10.0)?;
        vec3_range("table.half_extents", tb.half_extents, 1e-3, 10.0)?;
        range("table.friction", tb.friction, 0.0, 10.0)?;
        colour("table.colour", tb.colour)?;

        let g = &self.glass;
        range("glass.radius", g.radius, 0.005, 0.2)?;
        range("glass.height", g.height, 0.01, 0.5)?;
        range("glass.mass", g.mass, 1e-3, 10.0)?;
        range("glass.friction", g.friction, 0.0, 10.0)?;
        colour("glass.colour", g.colour)?;
        ordered("glass.spawn_deg", g.spawn_deg, -180.0, 180.0)?;
        range("glass.spawn_radius_jitter", g.spawn_radius_jitter, 0.0, 0.1)?;

        let a = &self.arm;
        vec3_range("arm.shoulder", a.shoulder, -10.0, 10.0)?;
        ordered("arm.limits_deg", a.limits_deg, -180.0, 180.0)?;
        range(
            "arm.start_deg",
            a.start_deg,
            a.limits_deg[0],
            a.limits_deg[1],
        )?;
        range("arm.max_step_deg", a.max_step_deg, 0.1, 90.0)?;
        range("arm.link_radius", a.link_radius, 1e-3, 0.2)?;
        range("arm.link_mass", a.link_mass, 1e-3, 100.0)?;
        range("arm.motor_stiffness", a.motor_stiffness, 0.0, 1e7)?;
        range("arm.motor_damping", a.motor_damping, 0.0, 1e6)?;
        range("arm.motor_max_force", a.motor_max_force, 1e-3, 1e7)?;
        colour("arm.colour", a.colour)?;
        range("arm.pedestal_radius", a.pedestal_radius, 1e-3, 0.5)?;
        colour("arm.pedestal_colour", a.pedestal_colour)?;
        range(
            "glass.spawn_deg[0]",
            g.spawn_deg[0],
            a.limits_deg[0],
            a.limits_deg[1],
        )?;
        range(
            "glass.spawn_deg[1]",
            g.spawn_deg[1],
            a.limits_deg[0],
            a.limits_deg[1],
        )?;

        let h = &self.hand;
        range("hand.reach", h.reach, 0.05, 2.0)?;
        vec3_range("hand.palm_half_extents", h.palm_half_extents, 1e-3, 0.5)?;
        range("hand.palm_gap", h.palm_gap, 0.0, 0.1)?;
        range("hand.finger_length", h.finger_length, 0.005, 0.5)?;
        range("hand.finger_radius", h.finger_radius, 1e-3, 0.05)?;
        range("hand.finger_mass", h.finger_mass, 1e-3, 10.0)?;
        range("hand.finger_friction", h.finger_friction, 0.0, 10.0)?;
        range("hand.finger_spread", h.finger_spread, g.radius, 0.5)?;
        range("hand.index_heights[0]", h.index_heights[0], -0.2, 0.2)?;
        range("hand.index_heights[1]", h.index_heights[1], -0.2, 0.2)?;
        // §V: the finger joints' range is ±160°.
        range("hand.open_deg", h.open_deg, 0.0, 160.0)?;
        range("hand.close_deg", h.close_deg, -160.0, 160.0)?;
        range("hand.motor_stiffness", h.motor_stiffness, 0.0, 1e7)?;
        range("hand.motor_damping", h.motor_damping, 0.0, 1e6)?;
        range("hand.motor_max_force", h.motor_max_force, 1e-3, 1e7)?;
        colour("hand.palm_colour", h.palm_colour)?;
        colour("hand.thumb_colour", h.thumb_colour)?;
        colour("hand.index_colour", h.index_colour)?;

        // The hand and the arm link clear the table: a body that starts inside a fixed one is
        // pushed out by rapier's solver at speeds that turn its state into NaN.
        let table_top = tb.center[1] + tb.half_extents[1];
        let below = h.palm_half_extents[1]
            .max(a.link_radius)
            .max(h.finger_radius - h.index_heights[0].min(h.index_heights[1]).min(0.0));
        if a.shoulder[1] - below < table_top {
            bail!(
                "field `arm.shoulder[1]` = {}: the hand would reach {below} m below it, under the \
                 table's top at {table_top} (`table.center[1]` + `table.half_extents[1]`)",
                a.shoulder[1]
            );
        }

        let c = &self.camera;
        vec3_range("camera.eye", c.eye, -100.0, 100.0)?;
        vec3_range("camera.target", c.target, -100.0, 100.0)?;
        vec3_range("camera.up", c.up, -1.0, 1.0)?;
        range("camera.fov_y_deg", c.fov_y_deg, 5.0, 150.0)?;
        // §V: the only input is a 64x32 frame; the learner's layers are sized for it.
        if c.width != 64 {
            bail!(
                "field `camera.width` = {} is not allowed: must be 64 (§V)",
                c.width
            );
        }
        if c.height != 32 {
            bail!(
                "field `camera.height` = {} is not allowed: must be 32 (§V)",
                c.height
            );
        }
        let fwd = glam::Vec3::from(c.target) - glam::Vec3::from(c.eye);
        if fwd.length() < 1e-3 {
            bail!("fields `camera.eye` and `camera.target` must differ");
        }
        if fwd.normalize().cross(glam::Vec3::from(c.up)).length() < 1e-3 {
            bail!("field `camera.up` must not be parallel to the view direction");
        }

        let l = &self.light;
        vec3_range("light.direction", l.direction, -1e3, 1e3)?;
        if glam::Vec3::from(l.direction).length() < 1e-6 {
            bail!("field `light.direction` must not be zero");
        }
        range("light.ambient", l.ambient, 0.0, 1.0)?;
        range("light.diffuse", l.diffuse, 0.0, 1.0)?;
        colour("light.background", l.background)?;
        Ok(())
    }
}

fn range(field: &str, v: f32, lo: f32, hi: f32) -> Result<()> {
    if !v.is_finite() || v < lo || v > hi {
        bail!("field `{field}` = {v} is out of range: allowed [{lo}, {hi}]");
    }
    Ok(())
}

fn vec3_range(field: &str, v: [f32; 3], lo: f32, hi: f32) -> Result<()> {
    for (i, x) in v.iter().enumerate() {
        range(&format!("{field}[{i}]"), *x, lo, hi)?;
    }
    Ok(())
}

fn colour(field: &str, v: [f32; 3]) -> Result<()> {
    vec3_range(field, v, 0.0, 1.0)
}

fn ordered(field: &str, v: [f32; 2], lo: f32, hi: f32) -> Result<()> {
    range(&format!("{field}[0]"), v[0], lo, hi)?;
    range(&format!("{field}[1]"), v[1], lo, hi)?;
    if v[0] > v[1] {
        bail!("field `{field}` = {v:?} must be ordered [low, high]");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_scene_is_valid() {
        let s = SceneSpec::from_toml_str(DEFAULT_SCENE_TOML, DEFAULT_SCENE_NAME).unwrap();
        assert_eq!(s.task.max_steps, 50);
        assert_eq!((s.camera.width, s.camera.height), (64, 32));
    }

    #[test]
    fn a_scene_argument_is_a_file_or_an_embedded_name() {
        let c = SceneSpec::load_arg(Path::new("nico_grasp_calibrated")).unwrap();
        assert_eq!(c, SceneSpec::embedded("nico_grasp_calibrated").unwrap());
        let dir = std::env::temp_dir().join(format!("lagrasp-scene-arg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("s.toml");
        std::fs::write(
            &f,
            DEFAULT_SCENE_TOML.replacen("radius = 0.03", "radius = 0.031", 1),
        )
        .unwrap();
        assert_eq!(SceneSpec::load_arg(&f).unwrap().glass.radius, 0.031);
        let err = SceneSpec::load_arg(&dir.join("nope.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("nope.toml") && err.contains("nico_grasp_author"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn out_of_range_names_field_and_range() {
        let text = DEFAULT_SCENE_TOML.replace("radius = 0.03", "radius = -1.0");
        let err = SceneSpec::from_toml_str(&text, "x.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("x.toml"), "{err}");
        assert!(err.contains("glass.radius"), "{err}");
        assert!(err.contains("[0.005, 0.2]"), "{err}");
    }

    #[test]
    fn the_author_scene_differs_from_the_default_only_in_the_workspace() {
        let d = SceneSpec::default_scene();
        let mut a = SceneSpec::embedded("nico_grasp_author").unwrap();
        assert_ne!(a, d);
        assert!(a.arm.limits_deg[1] - a.arm.limits_deg[0] <= 60.0);
        a.arm.limits_deg = d.arm.limits_deg;
        a.arm.start_deg = d.arm.start_deg;
        a.glass.spawn_deg = d.glass.spawn_deg;
        assert_eq!(a, d);
        let e = SceneSpec::embedded("nico").unwrap_err().to_string();
        assert!(e.contains("nico_grasp_author"), "{e}");
    }

    #[test]
    fn every_embedded_scene_ships_the_grip_test_turning_towards_the_start() {
        for (name, _) in EMBEDDED_SCENES {
            let s = SceneSpec::embedded(name).unwrap();
            assert_eq!(s.task.success_test, SuccessTest::Grip, "{name}");
            assert_eq!(
                s.task.check_direction,
                CheckDirection::TowardStart,
                "{name}"
            );
        }
        // The field is required: a scene file without it names it.
        let text = DEFAULT_SCENE_TOML.replace("success_test = \"grip\"\n", "");
        let err = SceneSpec::from_toml_str(&text, "old.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("success_test"), "{err}");
    }

    #[test]
    fn the_calibrated_scene_differs_from_the_author_scene_in_nine_fields() {
        let a = SceneSpec::embedded("nico_grasp_author").unwrap();
        let mut c = SceneSpec::embedded("nico_grasp_calibrated").unwrap();
        assert_eq!(a.task.close_motion, CloseMotion::MoveThenClose);
        assert_eq!(c.task.close_motion, CloseMotion::Hold);
        assert!(c.hand.reach < a.hand.reach);
        assert!(c.glass.radius > a.glass.radius);
        c.task.close_motion = a.task.close_motion;
        c.hand.reach = a.hand.reach;
        c.glass.radius = a.glass.radius;
        c.arm.link_mass = a.arm.link_mass;
        c.camera.eye = a.camera.eye;
        c.camera.target = a.camera.target;
        assert!(c.task.topple_tilt_deg < a.task.topple_tilt_deg);
        c.task.topple_tilt_deg = a.task.topple_tilt_deg;
        assert!(c.arm.shoulder[1] < a.arm.shoulder[1]);
        c.arm.shoulder = a.arm.shoulder;
        assert!(c.hand.close_deg > a.hand.close_deg);
        c.hand.close_deg = a.hand.close_deg;
        assert_eq!(c, a);
    }

    #[test]
    fn close_motion_defaults_to_move_then_close_and_rejects_unknown_values() {
        let old = SceneSpec::from_toml_str(DEFAULT_SCENE_TOML, "old.toml").unwrap();
        assert_eq!(old.task.close_motion, CloseMotion::MoveThenClose);
        let text = DEFAULT_SCENE_TOML.replace(
            "check_direction = ",
            "close_motion = \"hover\"\ncheck_direction = ",
        );
        let err = SceneSpec::from_toml_str(&text, "bad.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("bad.toml"), "{err}");
    }
}

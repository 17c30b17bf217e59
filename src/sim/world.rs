//! One grasp environment: a rapier3d world with the table, the glass and the arm (§V).
//!
//! The arm is one rapier multibody (reduced coordinates, so the chain cannot stretch): a fixed
//! pedestal, the shoulder revolute joint about the vertical axis, the arm link carrying the palm,
//! and three finger links (a thumb on the inner side of the hand, two index fingers on the outer
//! side) on revolute joints. Every joint is driven by a position motor; one command opens or
//! closes all fingers together.
//!
//! Architecture Invariant: the grasp is decided by physics. The glass moves with the hand only
//! because finger contacts and friction hold it; nothing here moves the glass, attaches it, or
//! decides success other than by measuring where rapier put it.

use std::sync::Arc;

use glam::{Quat, Vec3};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use rapier3d::prelude::*;

use crate::render::{Primitive, KIND_BOX, KIND_CAPSULE, KIND_CYLINDER};
use crate::scene::{CheckDirection, CloseMotion, SceneSpec, SuccessTest};

/// What one agent step produced.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepOutcome {
    /// r_ext (§V): success reward, topple reward, or 0.
    pub reward: f32,
    /// The episode ended (success, topple, or T steps).
    pub done: bool,
    /// The episode ended in an absorbing state (success or topple): no bootstrap past it.
    /// `done && !terminal` is a time-limit truncation.
    pub terminal: bool,
    pub success: bool,
    pub toppled: bool,
    /// The hand was closed this step, which runs the success test.
    pub grasp_attempt: bool,
    /// In a grasp attempt: the thumb and at least one index finger touched the glass on every
    /// physics step of the check rotation (fingers on both sides of it), whatever the scene's
    /// `success_test` ([`GraspWorld::gripping`]). Measured for every attempt, so that a run
    /// under the `distance` test can say how many of its successes were grips.
    pub gripped: bool,
    /// Physics steps this agent step ran.
    pub physics_steps: u32,
    /// Agent steps in the episode so far, this one included.
    pub episode_steps: u32,
    /// Sum of r_ext over the episode so far, this step included.
    pub episode_return: f32,
    /// The state observation after the step, before any reset ([`crate::sim::state`]; the
    /// final observation s_{t+1} where the episode ended). Filled by [`crate::sim::VecEnv`]
    /// when its worlds report state; zeros otherwise.
    pub state: super::StateObs,
}

/// The phase of an agent step a physics step belongs to (for [`TraceRow`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    Move,
    Close,
    Check,
    Release,
}

/// One physics step, recorded when tracing is on (tests and diagnostics).
#[derive(Clone, Copy, Debug)]
pub struct TraceRow {
    pub phase: Phase,
    pub glass: Vec3,
    pub hand_centre: Vec3,
    /// Fingers (of 3) with an active contact with the glass.
    pub finger_contacts: u32,
}

/// Privileged state: what the scripted oracle policy may look at (the learner never does).
#[derive(Clone, Copy, Debug)]
pub struct PrivilegedState {
    /// Measured shoulder angle [deg].
    pub shoulder_deg: f32,
    /// Current shoulder motor target [deg].
    pub shoulder_target_deg: f32,
    /// Shoulder angle at which the hand centre would sit at the glass [deg].
    pub glass_deg: f32,
    pub glass: Vec3,
    pub hand_centre: Vec3,
    /// Tilt of the glass's axis from vertical [deg].
    pub glass_tilt_deg: f32,
}

/// A rendered shape attached to a body.
#[derive(Clone, Copy, Debug)]
struct Shape {
    body: RigidBodyHandle,
    local: Pose,
    kind: u32,
    half: Vec3,
    colour: [f32; 3],
}

/// Handles into one built world.
struct Parts {
    arm: RigidBodyHandle,
    glass: RigidBodyHandle,
    glass_collider: ColliderHandle,
    shoulder_joint: MultibodyJointHandle,
    finger_joints: [MultibodyJointHandle; 3],
    finger_colliders: [ColliderHandle; 3],
    /// +1 or -1: the joint-angle sign that closes each finger.
    finger_close_sign: [f32; 3],
    shapes: Vec<Shape>,
}

/// One environment.
pub struct GraspWorld {
    scene: Arc<SceneSpec>,
    phys: PhysicsWorld,
    parts: Parts,
    rng: Pcg64,
    /// Shoulder motor target [rad].
    shoulder_target: f32,
    /// Sign of the last non-zero shoulder move; the check rotation goes the other way.
    last_move_sign: f32,
    t: u32,
    episode_return: f32,
    episodes: u64,
    /// Physics steps run since construction.
    pub physics_steps: u64,
    /// When set, the wall time spent inside rapier's `step` is added to `physics_nanos`
    /// (the physics bench compares it with the whole agent step).
    pub profile: bool,
    pub physics_nanos: u64,
    trace: Option<Vec<TraceRow>>,
    /// Where this episode's glass stands: (shoulder angle [deg], radius [m]).
    episode_glass: (f32, f32),
    /// The actions of this episode so far (a snapshot replays them).
    episode_actions: Vec<[f32; 2]>,
    /// The hand's command: closed (true) or open (the state observation's entry 5).
    hand_closed: bool,
}

/// What it takes to rebuild a world exactly, mid-episode: the episode's glass position and its
/// actions so far (replayed through rapier, which is deterministic), and the RNG after the
/// episode's draws. Much smaller than rapier's own state, and it cannot drift from it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WorldSnapshot {
    pub rng: Pcg64,
    pub glass: (f32, f32),
    pub actions: Vec<[f32; 2]>,
    pub episodes: u64,
    pub physics_steps: u64,
}

impl WorldSnapshot {
    /// Whether `scene` could have made this snapshot (a loaded file's check, before its actions
    /// are replayed through rapier): the glass where `scene` spawns glasses, and fewer actions
    /// than an episode's `task.max_steps`.
    pub fn check(&self, scene: &SceneSpec) -> anyhow::Result<()> {
        let (deg, r) = self.glass;
        let [lo, hi] = scene.glass.spawn_deg;
        let j = scene.glass.spawn_radius_jitter;
        let reach = scene.hand.reach;
        anyhow::ensure!(
            deg.is_finite()
                && (lo..=hi).contains(&deg)
                && r.is_finite()
                && (r - reach).abs() <= j + 1e-5,
            "a world's glass at ({deg}°, {r} m) is not where the scene spawns glasses \
             ({lo}° to {hi}°, {reach} ± {j} m)"
        );
        anyhow::ensure!(
            self.actions.len() < scene.task.max_steps as usize,
            "a world's episode has {} actions, but episodes end after {}",
            self.actions.len(),
            scene.task.max_steps
        );
        Ok(())
    }
}

impl GraspWorld {
    /// A new environment whose episodes are drawn from `seed`; starts an episode.
    pub fn new(scene: Arc<SceneSpec>, seed: u64) -> Self {
        let mut rng = Pcg64::seed_from_u64(seed);
        let (glass_deg, radius) = draw_glass(&scene, &mut rng);
        let (phys, parts) = build(&scene, glass_deg, radius);
        let shoulder_target = scene.arm.start_deg.to_radians();
        Self {
            scene,
            phys,
            parts,
            rng,
            shoulder_target,
            last_move_sign: 1.0,
            t: 0,
            episode_return: 0.0,
            episodes: 0,
            physics_steps: 0,
            profile: false,
            physics_nanos: 0,
            trace: None,
            episode_glass: (glass_deg, radius),
            episode_actions: Vec::new(),
            hand_closed: false,
        }
    }

    /// The world's state as a [`WorldSnapshot`].
    pub fn snapshot(&self) -> WorldSnapshot {
        WorldSnapshot {
            rng: self.rng.clone(),
            glass: self.episode_glass,
            actions: self.episode_actions.clone(),
            episodes: self.episodes,
            physics_steps: self.physics_steps,
        }
    }

    /// Rebuilds the world of a [`WorldSnapshot`]: the episode's start, then its actions.
    pub fn restore(scene: Arc<SceneSpec>, snap: &WorldSnapshot) -> Self {
        let mut w = Self::new(scene, 0);
        w.reset_with_glass(snap.glass.0, snap.glass.1);
        for &a in &snap.actions {
            w.step(a);
        }
        w.rng = snap.rng.clone();
        w.episodes = snap.episodes;
        w.physics_steps = snap.physics_steps;
        w
    }

    /// A new episode: the glass at a fresh random graspable position, the arm at its start.
    pub fn reset(&mut self) {
        let (glass_deg, radius) = draw_glass(&self.scene, &mut self.rng);
        self.reset_with_glass(glass_deg, radius);
    }

    /// A new episode with the glass centre at shoulder angle `glass_deg` and distance `radius`
    /// from the shoulder axis (tests and scripted scenarios).
    pub fn reset_with_glass(&mut self, glass_deg: f32, radius: f32) {
        let (phys, parts) = build(&self.scene, glass_deg, radius);
        self.episode_glass = (glass_deg, radius);
        self.episode_actions.clear();
        self.phys = phys;
        self.parts = parts;
        self.shoulder_target = self.scene.arm.start_deg.to_radians();
        // The episode starts at one end of the sweep, as if the arm had arrived from there:
        // a check before any move turns back towards the start.
        self.last_move_sign = 1.0;
        self.t = 0;
        self.episode_return = 0.0;
        self.episodes += 1;
        self.hand_closed = false;
    }

    pub fn scene(&self) -> &SceneSpec {
        &self.scene
    }

    /// Agent steps taken in the current episode.
    pub fn episode_steps(&self) -> u32 {
        self.t
    }

    /// Whether the hand's last command closed it (it opens again after a failed check).
    pub fn hand_closed(&self) -> bool {
        self.hand_closed
    }

    /// Records every physics step into a trace from now on (`None` turns it off).
    pub fn set_tracing(&mut self, on: bool) {
        self.trace = if on { Some(Vec::new()) } else { None };
    }

    /// Takes the recorded trace, leaving tracing on with an empty one.
    pub fn take_trace(&mut self) -> Vec<TraceRow> {
        self.trace.as_mut().map(std::mem::take).unwrap_or_default()
    }

    /// One bare rapier step of this world (what the physics bench compares an agent step with).
    pub fn physics_step(&mut self) {
        self.phys.step();
        self.physics_steps += 1;
    }

    /// One agent step: a = (a_shoulder, a_hand) in [-1, 1]^2 (values outside are clamped, NaN
    /// counts as 0). The shoulder target moves by `max_step_deg * a_shoulder`, clamped to the
    /// joint range (unless a_hand > 0 and the scene's `close_motion` is `hold`: then the shoulder
    /// stays), and the physics runs `steps_per_action` steps. If a_hand > 0 the hand closes
    /// and the success test of §V runs: the shoulder turns `check_rotation_deg` (the scene's
    /// `check_direction`: back towards the start, or opposite to its last move); the grasp
    /// succeeds if the glass-to-hand centre distance is then below `success_distance` and,
    /// under `success_test = "grip"`, fingers on both sides of the glass touched it on every
    /// step of the check; otherwise the hand opens and the shoulder turns back.
    /// The episode does not reset here; [`crate::sim::VecEnv`] does that.
    pub fn step(&mut self, action: [f32; 2]) -> StepOutcome {
        let sc = self.scene.clone();
        let clean = |v: f32| if v.is_nan() { 0.0 } else { v.clamp(-1.0, 1.0) };
        let (a_shoulder, a_hand) = (clean(action[0]), clean(action[1]));
        let (lo, hi) = (
            sc.arm.limits_deg[0].to_radians(),
            sc.arm.limits_deg[1].to_radians(),
        );
        let steps_before = self.physics_steps;
        let mut out = StepOutcome::default();
        self.episode_actions.push(action);

        let closing = a_hand > 0.0;
        let a_shoulder = match sc.task.close_motion {
            CloseMotion::Hold if closing => 0.0,
            _ => a_shoulder,
        };
        let target =
            (self.shoulder_target + (sc.arm.max_step_deg * a_shoulder).to_radians()).clamp(lo, hi);
        let moved = target - self.shoulder_target;
        if moved != 0.0 {
            self.last_move_sign = moved.signum();
        }
        self.set_shoulder_target(target);
        self.run(sc.physics.steps_per_action, Phase::Move);

        if !self.glass_toppled() && closing {
            out.grasp_attempt = true;
            self.set_hand(true);
            self.run(sc.physics.close_steps, Phase::Close);
            let back = match sc.task.check_direction {
                CheckDirection::OppositeLastMove => self.last_move_sign,
                CheckDirection::TowardStart => (target - sc.arm.start_deg.to_radians()).signum(),
            };
            let check = (target - back * sc.task.check_rotation_deg.to_radians()).clamp(lo, hi);
            self.set_shoulder_target(check);
            let mut gripped = true;
            for _ in 0..sc.physics.check_steps {
                self.run(1, Phase::Check);
                gripped &= self.gripping();
            }
            out.gripped = gripped;
            let near = self.glass_centre().distance(self.hand_centre()) < sc.task.success_distance;
            let held = match sc.task.success_test {
                SuccessTest::Distance => true,
                SuccessTest::Grip => gripped,
            };
            if !self.glass_toppled() && near && held {
                out.success = true;
            } else if !self.glass_toppled() {
                self.set_hand(false);
                self.set_shoulder_target(target);
                self.run(sc.physics.release_steps, Phase::Release);
            }
        }
        out.toppled = !out.success && self.glass_toppled();

        self.t += 1;
        out.reward = if out.success {
            sc.task.success_reward
        } else if out.toppled {
            sc.task.topple_reward
        } else {
            0.0
        };
        self.episode_return += out.reward;
        out.terminal = out.success || out.toppled;
        out.done = out.terminal || self.t >= sc.task.max_steps;
        out.physics_steps = (self.physics_steps - steps_before) as u32;
        out.episode_steps = self.t;
        out.episode_return = self.episode_return;
        out
    }

    fn run(&mut self, steps: u32, phase: Phase) {
        for _ in 0..steps {
            if self.profile {
                let t0 = std::time::Instant::now();
                self.phys.step();
                self.physics_nanos += t0.elapsed().as_nanos() as u64;
            } else {
                self.phys.step();
            }
            self.physics_steps += 1;
            if self.trace.is_some() {
                let row = TraceRow {
                    phase,
                    glass: self.glass_centre(),
                    hand_centre: self.hand_centre(),
                    finger_contacts: self.finger_contacts(),
                };
                if let Some(tr) = self.trace.as_mut() {
                    tr.push(row);
                }
            }
        }
    }

    fn set_shoulder_target(&mut self, target: f32) {
        self.shoulder_target = target;
        let a = &self.scene.arm;
        let (k, d, f) = (a.motor_stiffness, a.motor_damping, a.motor_max_force);
        set_motor(&mut self.phys, self.parts.shoulder_joint, target, k, d, f);
    }

    /// Opens or closes all fingers together (one command for the whole hand).
    fn set_hand(&mut self, closed: bool) {
        self.hand_closed = closed;
        let h = &self.scene.hand;
        for i in 0..3 {
            let s = self.parts.finger_close_sign[i];
            let q = if closed {
                s * h.close_deg.to_radians()
            } else {
                -s * h.open_deg.to_radians()
            };
            let j = self.parts.finger_joints[i];
            set_motor(
                &mut self.phys,
                j,
                q,
                h.motor_stiffness,
                h.motor_damping,
                h.motor_max_force,
            );
        }
    }

    /// Centre of the glass (its centre of mass, half way up).
    pub fn glass_centre(&self) -> Vec3 {
        self.phys.bodies[self.parts.glass].translation()
    }

    /// Centre of the hand: the point between the fingers where a grasped glass's centre sits.
    pub fn hand_centre(&self) -> Vec3 {
        let arm = self.phys.bodies[self.parts.arm].position();
        arm.transform_point(Vec3::new(self.scene.hand.reach, 0.0, 0.0))
    }

    /// Measured shoulder angle [rad]: rotation of the arm about +y.
    pub fn shoulder_angle(&self) -> f32 {
        let x = *self.phys.bodies[self.parts.arm].rotation() * Vec3::X;
        (-x.z).atan2(x.x)
    }

    /// Tilt of the glass's axis from vertical [rad].
    pub fn glass_tilt(&self) -> f32 {
        let up = *self.phys.bodies[self.parts.glass].rotation() * Vec3::Y;
        up.y.clamp(-1.0, 1.0).acos()
    }

    /// Toppled (§V): tilted past `topple_tilt_deg`, or off the table.
    pub fn glass_toppled(&self) -> bool {
        let g = self.glass_centre();
        let t = &self.scene.table;
        let off_table = (g.x - t.center[0]).abs() > t.half_extents[0]
            || (g.z - t.center[2]).abs() > t.half_extents[2]
            || g.y < t.center[1];
        off_table || self.glass_tilt() > self.scene.task.topple_tilt_deg.to_radians()
    }

    /// Fingers touching the glass (an active contact between their colliders).
    pub fn finger_contacts(&self) -> u32 {
        (0..3).filter(|&i| self.finger_touches(i)).count() as u32
    }

    /// Finger `i` (0 the thumb, 1 and 2 the index fingers) has an active contact with the glass.
    fn finger_touches(&self, i: usize) -> bool {
        self.phys
            .narrow_phase
            .contact_pair(self.parts.finger_colliders[i], self.parts.glass_collider)
            .is_some_and(|p| p.has_any_active_contact())
    }

    /// Fingers on both sides of the glass touch it: the thumb (inner side) and at least one
    /// of the two index fingers (outer side), by rapier's active contact pairs. A palm that
    /// pushes the glass, or one finger that drags it, is not a grip.
    pub fn gripping(&self) -> bool {
        self.finger_touches(0) && (self.finger_touches(1) || self.finger_touches(2))
    }

    /// What the scripted oracle may look at.
    pub fn privileged(&self) -> PrivilegedState {
        let g = self.glass_centre();
        let s = Vec3::from(self.scene.arm.shoulder);
        PrivilegedState {
            shoulder_deg: self.shoulder_angle().to_degrees(),
            shoulder_target_deg: self.shoulder_target.to_degrees(),
            glass_deg: (-(g.z - s.z)).atan2(g.x - s.x).to_degrees(),
            glass: g,
            hand_centre: self.hand_centre(),
            glass_tilt_deg: self.glass_tilt().to_degrees(),
        }
    }

    /// Number of primitives [`Self::primitives`] writes (the same for every world of a scene).
    pub fn primitive_count(&self) -> usize {
        self.parts.shapes.len()
    }

    /// Writes the world's shapes, in world space, for the renderer.
    pub fn primitives(&self, out: &mut [Primitive]) {
        for (o, s) in out.iter_mut().zip(&self.parts.shapes) {
            let pose = *self.phys.bodies[s.body].position() * s.local;
            *o = Primitive::new(s.kind, pose.translation, pose.rotation, s.half, s.colour);
        }
    }
}

/// Draws the glass's spawn angle [deg] and distance from the shoulder axis.
fn draw_glass(scene: &SceneSpec, rng: &mut Pcg64) -> (f32, f32) {
    let [lo, hi] = scene.glass.spawn_deg;
    let deg = if hi > lo {
        rng.random_range(lo..hi)
    } else {
        lo
    };
    let j = scene.glass.spawn_radius_jitter;
    let r = scene.hand.reach
        + if j > 0.0 {
            rng.random_range(-j..j)
        } else {
            0.0
        };
    (deg, r)
}

fn set_motor(phys: &mut PhysicsWorld, j: MultibodyJointHandle, q: f32, k: f32, d: f32, f: f32) {
    if let Some((mb, link)) = phys.multibody_joints.get_mut(j) {
        if let Some(l) = mb.link_mut(link) {
            l.joint.data.set_motor_position(JointAxis::AngX, q, k, d);
            l.joint.data.set_motor_max_force(JointAxis::AngX, f);
        }
    }
}

/// Builds a fresh world: the arm at its start angle with the hand open, the glass upright at
/// shoulder angle `glass_deg`, `radius` from the shoulder axis.
fn build(sc: &SceneSpec, glass_deg: f32, radius: f32) -> (PhysicsWorld, Parts) {
    let mut w = PhysicsWorld::new();
    w.gravity = Vec3::new(0.0, sc.physics.gravity, 0.0);
    w.integration_parameters.dt = sc.physics.dt;
    w.integration_parameters.num_solver_iterations = sc.physics.solver_iterations as usize;
    w.integration_parameters.length_unit = sc.physics.length_unit;
    let mut shapes = Vec::new();
    let id = Pose::IDENTITY;

    // Table: a fixed box whose top is the plane the glass stands on.
    let tb = &sc.table;
    let table = w
        .bodies
        .insert(RigidBodyBuilder::fixed().translation(tb.center.into()));
    let he = Vec3::from(tb.half_extents);
    w.colliders.insert_with_parent(
        ColliderBuilder::cuboid(he.x, he.y, he.z).friction(tb.friction),
        table,
        &mut w.bodies,
    );
    shapes.push(Shape {
        body: table,
        local: id,
        kind: KIND_BOX,
        half: he,
        colour: tb.colour,
    });

    // Pedestal: the fixed root of the arm's multibody, a column from the table to the shoulder.
    let a = &sc.arm;
    let shoulder = Vec3::from(a.shoulder);
    let table_top = tb.center[1] + tb.half_extents[1];
    let base = w
        .bodies
        .insert(RigidBodyBuilder::fixed().translation(shoulder));
    let col_h = 0.5 * (shoulder.y - table_top + a.link_radius).max(1e-3);
    let col_local = Pose::from_translation(Vec3::new(0.0, a.link_radius - col_h, 0.0));
    w.colliders.insert_with_parent(
        ColliderBuilder::cylinder(col_h, a.pedestal_radius).position(col_local),
        base,
        &mut w.bodies,
    );
    shapes.push(Shape {
        body: base,
        local: col_local,
        kind: KIND_CYLINDER,
        half: Vec3::new(a.pedestal_radius, col_h, 0.0),
        colour: a.pedestal_colour,
    });

    // Arm link, in its own frame: x points from the shoulder axis to the hand centre at
    // (reach, 0, 0); the hand's "C" opens towards -z, the direction the hand moves when the
    // shoulder angle grows; the palm closes the C at +z.
    let h = &sc.hand;
    let g = &sc.glass;
    let palm_he = Vec3::from(h.palm_half_extents);
    let palm_z = g.radius + h.palm_gap + palm_he.z;
    let arm = w.bodies.insert(
        RigidBodyBuilder::dynamic()
            .translation(shoulder)
            .can_sleep(false),
    );
    let (x0, x1) = (
        a.pedestal_radius,
        (h.reach - palm_he.x).max(a.pedestal_radius + 1e-3),
    );
    let link_local = Pose::from_parts(
        Vec3::new(0.5 * (x0 + x1), 0.0, palm_z),
        Quat::from_rotation_z(-std::f32::consts::FRAC_PI_2),
    );
    w.colliders.insert_with_parent(
        ColliderBuilder::capsule_y(0.5 * (x1 - x0), a.link_radius)
            .position(link_local)
            .mass(0.75 * a.link_mass),
        arm,
        &mut w.bodies,
    );
    shapes.push(Shape {
        body: arm,
        local: link_local,
        kind: KIND_CAPSULE,
        half: Vec3::new(a.link_radius, 0.5 * (x1 - x0), 0.0),
        colour: a.colour,
    });
    let palm_local = Pose::from_translation(Vec3::new(h.reach, 0.0, palm_z));
    w.colliders.insert_with_parent(
        ColliderBuilder::cuboid(palm_he.x, palm_he.y, palm_he.z)
            .position(palm_local)
            .mass(0.25 * a.link_mass),
        arm,
        &mut w.bodies,
    );
    shapes.push(Shape {
        body: arm,
        local: palm_local,
        kind: KIND_BOX,
        half: palm_he,
        colour: h.palm_colour,
    });
    let shoulder_joint = RevoluteJointBuilder::new(Vec3::Y)
        .limits([a.limits_deg[0].to_radians(), a.limits_deg[1].to_radians()])
        .motor_position(a.start_deg.to_radians(), a.motor_stiffness, a.motor_damping)
        .motor_max_force(a.motor_max_force);
    let shoulder_joint = w
        .multibody_joints
        .insert(base, arm, shoulder_joint, true)
        .expect("pedestal-shoulder is a valid multibody link");

    // Fingers: hinged at the front face of the palm, pointing along -z (into the C).
    // Thumb on the inner side (towards the shoulder), the two index fingers on the outer side.
    let hinge_z = g.radius + h.palm_gap;
    let fingers = [
        (h.reach - h.finger_spread, 0.0, -1.0, h.thumb_colour),
        (
            h.reach + h.finger_spread,
            h.index_heights[0],
            1.0,
            h.index_colour,
        ),
        (
            h.reach + h.finger_spread,
            h.index_heights[1],
            1.0,
            h.index_colour,
        ),
    ];
    let start = Quat::from_rotation_y(a.start_deg.to_radians());
    let finger_local = Pose::from_parts(
        Vec3::new(0.0, 0.0, -0.5 * h.finger_length),
        Quat::from_rotation_x(std::f32::consts::FRAC_PI_2),
    );
    let mut finger_joints = Vec::new();
    let mut finger_colliders = Vec::new();
    let mut finger_close_sign = [0.0; 3];
    for (i, &(fx, fy, close_sign, colour)) in fingers.iter().enumerate() {
        let hinge = Vec3::new(fx, fy, hinge_z);
        let body = w.bodies.insert(
            RigidBodyBuilder::dynamic()
                .translation(shoulder + start * hinge)
                .rotation(Vec3::Y * a.start_deg.to_radians())
                .can_sleep(false),
        );
        let c = w.colliders.insert_with_parent(
            ColliderBuilder::capsule_y(0.5 * h.finger_length, h.finger_radius)
                .position(finger_local)
                .mass(h.finger_mass)
                .friction(h.finger_friction)
                .friction_combine_rule(CoefficientCombineRule::Max),
            body,
            &mut w.bodies,
        );
        shapes.push(Shape {
            body,
            local: finger_local,
            kind: KIND_CAPSULE,
            half: Vec3::new(h.finger_radius, 0.5 * h.finger_length, 0.0),
            colour,
        });
        // §V: the finger joints' range is ±160°.
        let lim = 160f32.to_radians();
        let open = -close_sign * h.open_deg.to_radians();
        let joint = RevoluteJointBuilder::new(Vec3::Y)
            .local_anchor1(hinge)
            .local_anchor2(Vec3::ZERO)
            .limits([-lim, lim])
            .motor_position(open, h.motor_stiffness, h.motor_damping)
            .motor_max_force(h.motor_max_force);
        let j = w
            .multibody_joints
            .insert(arm, body, joint, true)
            .expect("arm-finger is a valid multibody link");
        finger_joints.push(j);
        finger_colliders.push(c);
        finger_close_sign[i] = close_sign;
    }

    // Joint coordinates at the episode start: the shoulder at `start_deg`, the hand open.
    let start_q: Vec<(MultibodyJointHandle, f32)> = std::iter::once((shoulder_joint, a.start_deg))
        .chain(
            finger_joints
                .iter()
                .zip(finger_close_sign)
                .map(|(&j, s)| (j, -s * h.open_deg)),
        )
        .map(|(j, deg)| (j, deg.to_radians()))
        .collect();
    let links: Vec<(usize, f32)> = start_q
        .iter()
        .filter_map(|&(j, q)| w.multibody_joints.get(j).map(|(_, l)| (l, q)))
        .collect();
    if let Some((mb, _)) = w.multibody_joints.get_mut(shoulder_joint) {
        let mut disp = vec![0.0; mb.ndofs()];
        for (link, q) in links {
            if let Some(l) = mb.link(link) {
                disp[l.assembly_id()] = q;
            }
        }
        mb.apply_displacements(&disp);
        mb.forward_kinematics(&w.bodies, true);
        mb.update_rigid_bodies(&mut w.bodies, true);
    }

    // The glass: a dynamic cylinder standing on the table, CCD on (it can be hit fast).
    let th = glass_deg.to_radians();
    let gpos = Vec3::new(
        shoulder.x + radius * th.cos(),
        table_top + 0.5 * g.height,
        shoulder.z - radius * th.sin(),
    );
    let glass = w.bodies.insert(
        RigidBodyBuilder::dynamic()
            .translation(gpos)
            .ccd_enabled(true)
            .can_sleep(false),
    );
    let glass_collider = w.colliders.insert_with_parent(
        ColliderBuilder::cylinder(0.5 * g.height, g.radius)
            .mass(g.mass)
            .friction(g.friction)
            .restitution(0.0),
        glass,
        &mut w.bodies,
    );
    shapes.push(Shape {
        body: glass,
        local: id,
        kind: KIND_CYLINDER,
        half: Vec3::new(g.radius, 0.5 * g.height, 0.0),
        colour: g.colour,
    });

    let parts = Parts {
        arm,
        glass,
        glass_collider,
        shoulder_joint,
        finger_joints: [finger_joints[0], finger_joints[1], finger_joints[2]],
        finger_colliders: [
            finger_colliders[0],
            finger_colliders[1],
            finger_colliders[2],
        ],
        finger_close_sign,
        shapes,
    };
    (w, parts)
}

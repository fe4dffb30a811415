//! The vehicle: a rapier3d quadrotor rigid body behind an autopilot emulation.
//!
//! The autopilot takes a body-frame velocity + yaw-rate setpoint and runs the usual
//! multicopter cascade at every physics step: velocity loop → desired acceleration →
//! desired attitude and collective thrust → attitude loop → body-rate loop → torques. Thrust
//! and torques pass a first-order motor lag and saturate at the airframe's limits; linear
//! drag acts on the hull. Collisions come from rapier's narrow phase.

use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

use crate::room::Room;

/// The paper's 6-d normalised control: body velocities (forward x, left y, up z), roll,
/// pitch and yaw rates, each in [-1, 1]. The expert uses only `vx`, `vz` and `yaw_rate`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Control {
    /// Forward body velocity, normalised.
    pub vx: f32,
    /// Leftward body velocity, normalised.
    pub vy: f32,
    /// Upward velocity, normalised.
    pub vz: f32,
    /// Roll rate (unused by the autopilot, kept for the paper's 6-d label).
    pub roll_rate: f32,
    /// Pitch rate (unused by the autopilot, kept for the paper's 6-d label).
    pub pitch_rate: f32,
    /// Yaw rate, normalised; positive turns left (counter-clockwise seen from above).
    pub yaw_rate: f32,
}

impl Control {
    /// As the paper's 6-vector.
    pub fn to_array(self) -> [f32; 6] {
        [self.vx, self.vy, self.vz, self.roll_rate, self.pitch_rate, self.yaw_rate]
    }
    /// From the paper's 6-vector.
    pub fn from_array(a: [f32; 6]) -> Self {
        Control { vx: a[0], vy: a[1], vz: a[2], roll_rate: a[3], pitch_rate: a[4], yaw_rate: a[5] }
    }
    /// Every component clamped to [-1, 1]; non-finite components become 0.
    pub fn clamped(self) -> Self {
        Control::from_array(self.to_array().map(|v| if v.is_finite() { v.clamp(-1.0, 1.0) } else { 0.0 }))
    }
}

/// An angle wrapped into [-π, π).
pub fn wrap_angle(a: f32) -> f32 {
    (a + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI
}

/// A physical velocity setpoint in the body frame (what MAVLink's BODY_NED velocity carries,
/// in this crate's FLU convention): metres/second and radians/second.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Setpoint {
    /// Forward velocity.
    pub forward: f32,
    /// Leftward velocity.
    pub left: f32,
    /// Upward velocity.
    pub up: f32,
    /// Yaw rate, positive counter-clockwise.
    pub yaw_rate: f32,
}

/// Airframe, autopilot and limits. Defaults approximate a 0.5 kg indoor quadrotor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct VehicleParams {
    /// Mass (kg).
    pub mass: f32,
    /// Principal inertia (kg m²).
    pub inertia: [f32; 3],
    /// Hull half extents (m): the collision box.
    pub half_extents: [f32; 3],
    /// Maximum collective thrust as a multiple of weight.
    pub max_thrust_to_weight: f32,
    /// Maximum body torque (N m) per axis.
    pub max_torque: [f32; 3],
    /// Linear drag coefficient (N per m/s) per body axis.
    pub drag: [f32; 3],
    /// Motor time constant (s).
    pub motor_time_constant: f32,
    /// A normalised velocity of 1 maps to this speed (m/s) horizontally.
    pub max_speed: f32,
    /// A normalised vz of 1 maps to this climb rate (m/s).
    pub max_vertical_speed: f32,
    /// A normalised yaw rate of 1 maps to this rate (rad/s).
    pub max_yaw_rate: f32,
    /// Velocity loop gain (1/s).
    pub velocity_gain: f32,
    /// Attitude loop gain (1/s).
    pub attitude_gain: f32,
    /// Body-rate loop gain (1/s).
    pub rate_gain: f32,
    /// Largest tilt the autopilot commands (rad).
    pub max_tilt: f32,
}

impl Default for VehicleParams {
    fn default() -> Self {
        VehicleParams {
            mass: 0.5,
            inertia: [0.0045, 0.0045, 0.008],
            half_extents: [0.18, 0.18, 0.05],
            max_thrust_to_weight: 2.0,
            max_torque: [0.15, 0.15, 0.05],
            drag: [0.25, 0.25, 0.35],
            motor_time_constant: 0.02,
            max_speed: 1.0,
            max_vertical_speed: 1.0,
            max_yaw_rate: 1.0,
            velocity_gain: 2.5,
            attitude_gain: 8.0,
            rate_gain: 25.0,
            max_tilt: 0.35,
        }
    }
}

impl VehicleParams {
    /// `sp` within the autopilot's advertised limits (`max_speed`, `max_vertical_speed`,
    /// `max_yaw_rate`, the MPC_*_MAX parameters); a non-finite value is 0.
    pub fn limit(&self, sp: Setpoint) -> Setpoint {
        let lim = |v: f32, max: f32| if v.is_finite() { v.clamp(-max, max) } else { 0.0 };
        Setpoint {
            forward: lim(sp.forward, self.max_speed),
            left: lim(sp.left, self.max_speed),
            up: lim(sp.up, self.max_vertical_speed),
            yaw_rate: lim(sp.yaw_rate, self.max_yaw_rate),
        }
    }

    /// The physical setpoint a normalised control asks for.
    pub fn setpoint(&self, c: Control) -> Setpoint {
        let c = c.clamped();
        Setpoint {
            forward: c.vx * self.max_speed,
            left: c.vy * self.max_speed,
            up: c.vz * self.max_vertical_speed,
            yaw_rate: c.yaw_rate * self.max_yaw_rate,
        }
    }
}

impl Pose {
    /// Whether every value is finite.
    pub fn is_finite(&self) -> bool {
        self.position
            .iter()
            .chain(&[self.roll, self.pitch, self.yaw])
            .chain(&self.velocity)
            .chain(&self.body_rates)
            .all(|v| v.is_finite())
    }
}

/// The vehicle's kinematic state in the world frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    /// Position (m).
    pub position: [f32; 3],
    /// Roll (rad), about the body's forward axis.
    pub roll: f32,
    /// Pitch (rad), positive nose up.
    pub pitch: f32,
    /// Yaw (rad): 0 faces +x, π/2 faces +y (down the room).
    pub yaw: f32,
    /// World velocity (m/s).
    pub velocity: [f32; 3],
    /// Body angular velocity (rad/s).
    pub body_rates: [f32; 3],
}

/// What a collision hit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Surface {
    /// The floor.
    Floor,
    /// The ceiling.
    Ceiling,
    /// An outer wall of the room.
    Wall,
    /// Obstacle number n (index into `Room::obstacles`).
    Obstacle(usize),
    /// Nothing was hit, but the vehicle's state became non-finite: the flight ends as a
    /// crash rather than freezing.
    Diverged,
}

/// The physics world: the room's static boxes and the quadrotor.
pub struct Physics {
    params: VehicleParams,
    dt: f32,
    pipeline: PhysicsPipeline,
    integration: IntegrationParameters,
    islands: IslandManager,
    broad_phase: DefaultBroadPhase,
    narrow_phase: NarrowPhase,
    bodies: RigidBodySet,
    colliders: ColliderSet,
    impulse_joints: ImpulseJointSet,
    multibody_joints: MultibodyJointSet,
    ccd: CCDSolver,
    drone: RigidBodyHandle,
    drone_collider: ColliderHandle,
    /// Collider handle → surface, for crash reports.
    surfaces: Vec<(ColliderHandle, Surface)>,
    /// Actual (lagged) thrust and body torque.
    thrust: f32,
    torque: Vector3<f32>,
}

const GRAVITY: f32 = 9.81;

impl Physics {
    /// Build the room and place the drone at `position` with `yaw`, hovering.
    pub fn new(room: &Room, params: VehicleParams, physics_hz: f32, position: [f32; 3], yaw: f32) -> Self {
        let mut bodies = RigidBodySet::new();
        let mut colliders = ColliderSet::new();
        let mut surfaces = Vec::new();
        for (i, (b, _mat)) in room.boxes().into_iter().enumerate() {
            let c = b.center();
            let h = b.half_extents();
            let handle = colliders
                .insert(ColliderBuilder::cuboid(h[0], h[1], h[2]).translation(vector![c[0], c[1], c[2]]).build());
            let surface = match i {
                0 => Surface::Floor,
                1 => Surface::Ceiling,
                2..=5 => Surface::Wall,
                n => Surface::Obstacle(n - 6),
            };
            surfaces.push((handle, surface));
        }
        let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
        let body = RigidBodyBuilder::dynamic()
            .pose(Isometry::from_parts(Translation::new(position[0], position[1], position[2]), rot))
            .additional_mass_properties(MassProperties::new(
                point![0.0, 0.0, 0.0],
                params.mass,
                vector![params.inertia[0], params.inertia[1], params.inertia[2]],
            ))
            .can_sleep(false)
            .build();
        let drone = bodies.insert(body);
        let he = params.half_extents;
        let drone_collider = colliders.insert_with_parent(
            ColliderBuilder::cuboid(he[0], he[1], he[2]).density(0.0).build(),
            drone,
            &mut bodies,
        );
        let integration = IntegrationParameters { dt: 1.0 / physics_hz, ..Default::default() };
        let mut p = Physics {
            params,
            dt: 1.0 / physics_hz,
            pipeline: PhysicsPipeline::new(),
            integration,
            islands: IslandManager::new(),
            broad_phase: DefaultBroadPhase::new(),
            narrow_phase: NarrowPhase::new(),
            bodies,
            colliders,
            impulse_joints: ImpulseJointSet::new(),
            multibody_joints: MultibodyJointSet::new(),
            ccd: CCDSolver::new(),
            drone,
            drone_collider,
            surfaces,
            thrust: params.mass * GRAVITY,
            torque: Vector3::zeros(),
        };
        // A step without gravity or forces leaves the drone at rest and fills the broad
        // phase, so scene queries (the depth camera) work before the first control step.
        p.pipeline.step(
            &vector![0.0, 0.0, 0.0],
            &p.integration,
            &mut p.islands,
            &mut p.broad_phase,
            &mut p.narrow_phase,
            &mut p.bodies,
            &mut p.colliders,
            &mut p.impulse_joints,
            &mut p.multibody_joints,
            &mut p.ccd,
            &(),
            &(),
        );
        p
    }

    /// Vehicle parameters.
    pub fn params(&self) -> &VehicleParams {
        &self.params
    }

    /// Physics step length (s).
    pub fn dt(&self) -> f32 {
        self.dt
    }

    /// Current pose.
    pub fn pose(&self) -> Pose {
        let b = &self.bodies[self.drone];
        let p = b.position();
        let (roll, pitch, yaw) = p.rotation.euler_angles();
        let w_body = p.rotation.inverse() * b.angvel();
        let v = b.linvel();
        Pose {
            position: [p.translation.x, p.translation.y, p.translation.z],
            // euler_angles gives rotations about x, y, z; with yaw 0 facing +x, body x is
            // forward, so roll is about x and pitch about y (positive y-rotation = nose down).
            roll,
            pitch: -pitch,
            yaw,
            velocity: [v.x, v.y, v.z],
            body_rates: [w_body.x, w_body.y, w_body.z],
        }
    }

    /// The drone's rotation (body → world).
    pub fn rotation(&self) -> UnitQuaternion<f32> {
        self.bodies[self.drone].position().rotation
    }

    /// Put the vehicle at rest, level, at height `z` (standing on its landing gear), its
    /// heading kept and its motors at hover thrust.
    pub fn settle(&mut self, z: f32) {
        let (_, _, yaw) = self.rotation().euler_angles();
        let p = self.pose().position;
        let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
        let body = &mut self.bodies[self.drone];
        body.set_position(Isometry::from_parts(Translation::new(p[0], p[1], z), rot), true);
        body.set_linvel(Vector3::zeros(), true);
        body.set_angvel(Vector3::zeros(), true);
        self.thrust = self.params.mass * GRAVITY;
        self.torque = Vector3::zeros();
    }

    /// Advance one physics step under `sp`. Returns what the drone collided with, if anything.
    pub fn step(&mut self, sp: Setpoint) -> Option<Surface> {
        let prm = self.params;
        let (rot, v, w) = {
            let b = &self.bodies[self.drone];
            (b.position().rotation, *b.linvel(), *b.angvel())
        };
        let r = rot.to_rotation_matrix();
        let (_, _, yaw) = rot.euler_angles();
        let (s, c) = yaw.sin_cos();
        // Velocity loop, in the world frame; body velocities are rotated by yaw only (as PX4
        // does for BODY_NED).
        let v_sp = Vector3::new(c * sp.forward - s * sp.left, s * sp.forward + c * sp.left, sp.up);
        let drag_body = -Vector3::new(prm.drag[0], prm.drag[1], prm.drag[2]).component_mul(&(r.inverse() * v));
        let drag = r * drag_body;
        let mut a_des = (v_sp - v) * prm.velocity_gain - drag / prm.mass;
        let max_h = GRAVITY * prm.max_tilt.tan();
        let h = (a_des.x * a_des.x + a_des.y * a_des.y).sqrt();
        if h > max_h {
            a_des.x *= max_h / h;
            a_des.y *= max_h / h;
        }
        a_des.z = (a_des.z + GRAVITY).max(0.2 * GRAVITY);
        // Desired attitude: body z along the demanded acceleration, heading kept at the
        // current yaw (the yaw-rate setpoint acts in the rate loop).
        let b3 = a_des.normalize();
        let heading = Vector3::new(c, s, 0.0);
        let b2 = b3.cross(&heading).normalize();
        let b1 = b2.cross(&b3);
        let r_des = Matrix3::from_columns(&[b1, b2, b3]);
        let rm = *r.matrix();
        let e = 0.5 * (r_des.transpose() * rm - rm.transpose() * r_des);
        let e_r = Vector3::new(e[(2, 1)], e[(0, 2)], e[(1, 0)]);
        let mut w_des = -e_r * prm.attitude_gain;
        w_des.z += sp.yaw_rate;
        let w_body = r.inverse() * w;
        let j = Vector3::new(prm.inertia[0], prm.inertia[1], prm.inertia[2]);
        let mut tau = (w_des - w_body).component_mul(&j) * prm.rate_gain + w_body.cross(&w_body.component_mul(&j));
        for i in 0..3 {
            tau[i] = tau[i].clamp(-prm.max_torque[i], prm.max_torque[i]);
        }
        let thrust_cmd =
            (prm.mass * a_des.dot(&(rm * Vector3::z()))).clamp(0.0, prm.max_thrust_to_weight * prm.mass * GRAVITY);
        // First-order motor lag.
        let k = (self.dt / prm.motor_time_constant).min(1.0);
        self.thrust += (thrust_cmd - self.thrust) * k;
        self.torque += (tau - self.torque) * k;

        let body = &mut self.bodies[self.drone];
        body.reset_forces(false);
        body.reset_torques(false);
        body.add_force(r * Vector3::new(0.0, 0.0, self.thrust) + drag, true);
        body.add_torque(r * self.torque, true);

        self.pipeline.step(
            &vector![0.0, 0.0, -GRAVITY],
            &self.integration,
            &mut self.islands,
            &mut self.broad_phase,
            &mut self.narrow_phase,
            &mut self.bodies,
            &mut self.colliders,
            &mut self.impulse_joints,
            &mut self.multibody_joints,
            &mut self.ccd,
            &(),
            &(),
        );
        self.collision()
    }

    /// The surface the drone is touching, if any.
    pub fn collision(&self) -> Option<Surface> {
        self.narrow_phase.contact_pairs_with(self.drone_collider).find(|pair| pair.has_any_active_contact).and_then(
            |pair| {
                let other = if pair.collider1 == self.drone_collider { pair.collider2 } else { pair.collider1 };
                self.surfaces.iter().find(|(h, _)| *h == other).map(|(_, s)| *s)
            },
        )
    }

    /// Cast a world-frame ray from `origin` along unit `dir` against the room (never the
    /// drone); returns the hit distance up to `max`.
    pub fn cast_ray(&self, origin: [f32; 3], dir: [f32; 3], max: f32) -> Option<f32> {
        let qp = self.broad_phase.as_query_pipeline(
            self.narrow_phase.query_dispatcher(),
            &self.bodies,
            &self.colliders,
            QueryFilter::default().exclude_rigid_body(self.drone),
        );
        let ray = Ray::new(point![origin[0], origin[1], origin[2]], vector![dir[0], dir[1], dir[2]]);
        qp.cast_ray(&ray, max, true).map(|(_, toi)| toi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::room::RoomSet;

    fn fly(sp: Setpoint, seconds: f32) -> (Pose, Pose) {
        let room = RoomSet::Rc1.room(0).expect("room");
        let mut p =
            Physics::new(&room, VehicleParams::default(), 250.0, [0.0, -16.0, 1.5], std::f32::consts::FRAC_PI_2);
        let start = p.pose();
        for _ in 0..(seconds * 250.0) as usize {
            assert_eq!(p.step(sp), None);
        }
        (start, p.pose())
    }

    #[test]
    fn hovers_with_zero_setpoint() {
        let (a, b) = fly(Setpoint::default(), 3.0);
        for i in 0..3 {
            assert!((a.position[i] - b.position[i]).abs() < 0.05, "drifted {a:?} -> {b:?}");
        }
    }

    #[test]
    fn tracks_forward_climb_and_yaw_setpoints() {
        let (a, b) = fly(Setpoint { forward: 0.5, left: 0.0, up: 0.2, yaw_rate: 0.0 }, 4.0);
        let dy = b.position[1] - a.position[1];
        assert!(dy > 1.5 && dy < 2.1, "forward (+y) moved {dy}");
        assert!((b.velocity[1] - 0.5).abs() < 0.05, "forward speed {}", b.velocity[1]);
        assert!((b.position[2] - a.position[2] - 0.8).abs() < 0.2);
        let (a, b) = fly(Setpoint { forward: 0.0, left: 0.0, up: 0.0, yaw_rate: 0.5 }, 2.0);
        let dyaw = b.yaw - a.yaw;
        assert!((dyaw - 1.0).abs() < 0.1, "yawed {dyaw}");
    }

    #[test]
    fn flying_into_the_floor_is_a_floor_crash() {
        let room = RoomSet::Rc1.room(0).expect("room");
        let mut p = Physics::new(&room, VehicleParams::default(), 250.0, [0.0, -16.0, 0.5], 1.0);
        let hit = (0..2000).find_map(|_| p.step(Setpoint { up: -1.0, ..Default::default() }));
        assert_eq!(hit, Some(Surface::Floor));
    }

    #[test]
    fn ray_casts_see_the_room_not_the_drone() {
        let room = RoomSet::Rc1.room(0).expect("room");
        let p = Physics::new(&room, VehicleParams::default(), 250.0, [0.0, -16.0, 1.5], 1.0);
        let d = p.cast_ray([0.0, -16.0, 1.5], [0.0, 0.0, -1.0], 10.0).expect("floor");
        assert!((d - 1.5).abs() < 1e-4, "floor at {d}");
        // The block of rc1:0 starts at y = -9.5.
        let d = p.cast_ray([0.0, -16.0, 0.3], [0.0, 1.0, 0.0], 10.0).expect("block");
        assert!((d - 6.5).abs() < 1e-3, "block at {d}");
    }
}

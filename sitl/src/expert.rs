//! The automated expert: behaviour arbitration of reactive obstacle avoidance on the depth
//! image with heading to the next waypoint, plus optional Ornstein–Uhlenbeck noise.
//!
//! * **Waypoint behaviour** (privileged: the expert knows its pose and the room's waypoints,
//!   as the paper's does): yaw toward the next waypoint with a proportional gain, and glide
//!   toward the waypoint's height so that it is reached `climb_lead_s` before the obstacle.
//! * **Obstacle avoidance**: every depth pixel closer than `avoid_distance` that lies in the
//!   flight corridor (a box around the drone's level path) pushes away from it — up if below
//!   the drone, down if above, and yaw away from the side it is on — weighted by closeness.
//! * **Arbitration**: `u = (1 - w_o a) u_goal + w_o a u_obstacle`, where `a` in [0, 1] is the
//!   avoidance behaviour's activation and `w_o` the obstacle weight (0.8, the authors' value;
//!   the goal weight is its complement 0.2 when the obstacle behaviour is fully active).
//!   Forward speed drops as `a` grows.
//!
//! Output is the paper's 6-d control with only vx, vz and yaw rate non-zero.

use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::camera::depth::{DepthCamera, DepthImage};
use crate::room::{ObstacleKind, Room};
use crate::vehicle::{Control, Pose, VehicleParams, wrap_angle as wrap};

/// Ornstein–Uhlenbeck noise on the expert's yaw-rate command.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NoiseParams {
    /// Mean-reversion rate (1/s).
    pub theta: f32,
    /// Stationary standard deviation, in normalised yaw-rate units.
    pub std: f32,
}

/// Expert tuning.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ExpertParams {
    /// Cruise speed (m/s); the paper's expert flies at about 0.4.
    pub forward_speed: f32,
    /// Yaw-rate gain on heading error (normalised units per radian).
    pub goal_gain: f32,
    /// Weight of the obstacle behaviour when fully active.
    pub obstacle_weight: f32,
    /// Reach the waypoint height this long before the waypoint (s).
    pub climb_lead_s: f32,
    /// Largest vertical speed the waypoint behaviour asks for (m/s).
    pub max_climb: f32,
    /// Height to hold where no obstacle constrains it.
    pub cruise_height: f32,
    /// Half width of the flight corridor (m).
    pub corridor_half_width: f32,
    /// Half height of the flight corridor (m).
    pub corridor_half_height: f32,
    /// Depth returns closer than this activate avoidance (m).
    pub avoid_distance: f32,
    /// Noise on the yaw-rate command; `None` switches it off.
    pub noise: Option<NoiseParams>,
    /// Turn toward a wall's opening only once the wall's near face is this close ahead (m);
    /// farther away, hold the room's axis. `None` (the paper's expert): turn toward the next
    /// opening from anywhere, however far. A horizon within the camera's sight makes the
    /// turn a function of what the student's camera shows: from the start an opening 20 m
    /// away is a few pixels of a 128 × 72 image, or hidden behind the block and overhang.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub turn_horizon: Option<f32>,
}

impl Default for ExpertParams {
    fn default() -> Self {
        ExpertParams {
            forward_speed: 0.4,
            goal_gain: 1.5,
            obstacle_weight: 0.8,
            climb_lead_s: 2.5,
            max_climb: 0.5,
            cruise_height: 1.5,
            corridor_half_width: 0.45,
            corridor_half_height: 0.3,
            avoid_distance: 1.5,
            noise: Some(NoiseParams { theta: 1.0, std: 0.05 }),
            turn_horizon: None,
        }
    }
}

/// A waypoint with the y at which the expert considers it passed.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Goal {
    /// Heading target; `None` for goals that only constrain height (block, overhang), so
    /// the drone already turns toward the next opening.
    heading: Option<Heading>,
    /// Height to hold, and the y by which to have reached it.
    z: Option<f32>,
    z_by_y: f32,
    /// The goal counts as passed once the drone's y exceeds this.
    pass_y: f32,
}

/// Where a goal that sets the heading lies, and where its obstacle begins (a wall's near
/// face, which sets the turn horizon; −∞ for the far side, always in sight).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Heading {
    x: f32,
    y: f32,
    near_y: f32,
}

/// The expert pilot.
#[derive(Debug, Clone)]
pub struct Expert {
    params: ExpertParams,
    vehicle: VehicleParams,
    goals: Vec<Goal>,
    next: usize,
    noise: OuNoise,
}

/// An Ornstein–Uhlenbeck process sampled once per camera frame on its own seeded stream
/// (exact discretisation, so the noise does not depend on the frame rate's step size).
#[derive(Debug, Clone)]
pub struct OuNoise {
    params: Option<NoiseParams>,
    value: f32,
    rng: ChaCha8Rng,
    frame_dt: f32,
}

impl OuNoise {
    /// The process `params` (`None`: always zero) at frames of `frame_dt` seconds, seeded by
    /// `seed`; it starts at zero.
    pub fn new(params: Option<NoiseParams>, frame_dt: f32, seed: u64) -> Self {
        OuNoise { params, value: 0.0, rng: ChaCha8Rng::seed_from_u64(seed), frame_dt }
    }

    /// `x` plus the next frame's value; `x` itself, bit for bit, when the process is off
    /// (not `x + 0.0`, which would turn −0.0 into +0.0).
    pub fn add_to(&mut self, x: f32) -> f32 {
        let Some(n) = self.params else { return x };
        let a = (-n.theta * self.frame_dt).exp();
        let gauss = self.gaussian();
        self.value = a * self.value + n.std * (1.0 - a * a).sqrt() * gauss;
        x + self.value
    }

    fn gaussian(&mut self) -> f32 {
        // Box–Muller on the seeded stream: stable across platforms and rand versions.
        let u1: f32 = self.rng.random::<f32>().max(1e-7);
        let u2: f32 = self.rng.random();
        (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
    }
}

/// What the avoidance behaviour concluded from one depth image.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Avoidance {
    /// Activation in [0, 1].
    pub activation: f32,
    /// Vertical push, normalised, positive up.
    pub vz: f32,
    /// Yaw push, normalised, positive left.
    pub yaw: f32,
}

impl Expert {
    /// An expert for `room`, with its noise seeded by `seed`; it decides once per camera
    /// frame of length `frame_dt` seconds.
    pub fn new(room: &Room, params: ExpertParams, vehicle: VehicleParams, frame_dt: f32, seed: u64) -> Self {
        let wps = room.waypoints();
        let goals = wps
            .iter()
            .enumerate()
            .map(|(i, w)| {
                let ob = room.obstacles.get(i);
                match ob.map(|o| (o.kind, o.aabb)) {
                    // Block and overhang: be at height before the near face, keep it until
                    // past the far face.
                    Some((ObstacleKind::Block | ObstacleKind::Overhang, b)) => {
                        Goal { heading: None, z: w.z, z_by_y: b.min[1] - 0.5, pass_y: b.max[1] + 0.4 }
                    }
                    Some((ObstacleKind::Wall, b)) => {
                        let heading = Some(Heading { x: w.x, y: w.y, near_y: b.min[1] });
                        Goal { heading, z: w.z, z_by_y: w.y, pass_y: w.y }
                    }
                    None => {
                        let heading = Some(Heading { x: w.x, y: w.y, near_y: f32::NEG_INFINITY });
                        Goal { heading, z: w.z, z_by_y: w.y, pass_y: w.y }
                    }
                }
            })
            .collect();
        Expert { params, vehicle, goals, next: 0, noise: OuNoise::new(params.noise, frame_dt, seed) }
    }

    /// Parameters.
    pub fn params(&self) -> &ExpertParams {
        &self.params
    }

    /// The reactive avoidance behaviour on one depth image taken from camera rotation `rot`.
    pub fn avoidance(
        &self,
        camera: &DepthCamera,
        depth: &DepthImage,
        rot: &UnitQuaternion<f32>,
        yaw: f32,
    ) -> Avoidance {
        let p = &self.params;
        let (s, c) = yaw.sin_cos();
        let fwd = Vector3::new(c, s, 0.0);
        let left = Vector3::new(-s, c, 0.0);
        let (mut wsum, mut vz, mut yw, mut act) = (0.0f32, 0.0f32, 0.0f32, 0.0f32);
        for (i, &d) in depth.data.iter().enumerate() {
            if d >= depth.range {
                continue;
            }
            let off = rot * (camera.ray(i) * d);
            let (f, l, h) = (off.dot(&fwd), off.dot(&left), off.z);
            if f <= 0.0 || f >= p.avoid_distance || l.abs() > p.corridor_half_width || h.abs() > p.corridor_half_height
            {
                continue;
            }
            let w = ((p.avoid_distance - f) / p.avoid_distance).powi(2);
            wsum += w;
            vz += w * if h < 0.0 { 1.0 } else { -1.0 };
            yw += w * if l > 0.0 { -1.0 } else { 1.0 };
            act = act.max(w);
        }
        if wsum == 0.0 {
            return Avoidance::default();
        }
        Avoidance { activation: act.sqrt(), vz: vz / wsum, yaw: yw / wsum }
    }

    /// The expert's control for this frame. Advances the waypoint and the noise state.
    pub fn control(
        &mut self,
        pose: &Pose,
        camera: &DepthCamera,
        depth: &DepthImage,
        rot: &UnitQuaternion<f32>,
    ) -> Control {
        let p = self.params;
        let [x, y, z] = pose.position;
        while self.next + 1 < self.goals.len() && y > self.goals[self.next].pass_y {
            self.next += 1;
        }
        // Heading to the next waypoint that sets one (the last always does), once its
        // obstacle is within the turn horizon; until then straight down the room.
        let Heading { x: gx, y: gy, near_y } = self.goals[self.next..]
            .iter()
            .find_map(|g| g.heading)
            .unwrap_or(Heading { x, y: y + 1.0, near_y: f32::NEG_INFINITY });
        let (hx, hy) = match p.turn_horizon {
            Some(h) if near_y - y > h => (x, y + 1.0),
            _ => (gx, gy),
        };
        let e_yaw = wrap((hy - y).atan2(hx - x) - pose.yaw);
        let yaw_goal = (p.goal_gain * e_yaw).clamp(-1.0, 1.0);
        // Height: this waypoint's, else the next constrained one's, else cruise.
        let (tz, ty) =
            self.goals[self.next..].iter().find_map(|w| w.z.map(|wz| (wz, w.z_by_y))).unwrap_or((p.cruise_height, gy));
        // Distance along the room to where the height must be reached (zero once past it).
        let dist = (ty - y).max(0.0);
        let t = (dist / p.forward_speed - p.climb_lead_s).max(1.0);
        let vz_goal = ((tz - z) / t).clamp(-p.max_climb, p.max_climb) / self.vehicle.max_vertical_speed;
        let av = self.avoidance(camera, depth, rot, pose.yaw);
        let k = p.obstacle_weight * av.activation;
        let yaw = self.noise.add_to((1.0 - k) * yaw_goal + k * av.yaw);
        let vz = (1.0 - k) * vz_goal + k * av.vz;
        // Slow down while avoiding and while turning hard toward a waypoint.
        let speed = p.forward_speed * (1.0 - 0.6 * av.activation) * (1.0 - 0.5 * e_yaw.abs().min(1.0));
        Control { vx: speed / self.vehicle.max_speed, vz, yaw_rate: yaw, ..Default::default() }.clamped()
    }
}

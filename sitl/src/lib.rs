//! crossroom-sitl: the software-in-the-loop world the crossroom firmware flies in.
//!
//! * [`room`] — room specs (TOML/JSON), seeded rooms, the RC1 and RC2 sets;
//! * [`vehicle`] — the rapier3d quadrotor behind a velocity-setpoint autopilot emulation;
//! * [`camera`] — the wgpu RGB camera rig and the expert's ray-cast depth camera;
//! * [`expert`] — the behaviour-arbitration expert;
//! * [`sim`] — the lockstep stepping API used by the other crates;
//! * [`fleet`] — many expert flights on every core, written as CSV and PNG;
//! * [`bench`] — the simulator's lockstep throughput, one room or a batch;
//! * [`plot`] — top and side views of rooms and flights as PNG;
//! * [`server`] — the MAVLink autopilot and camera endpoint (`crossroom-sitl serve`);
//! * `video` (feature `video`) — the camera as a GStreamer video stream (`serve --video-out`).

pub mod bench;
pub mod camera;
pub mod expert;
pub mod fleet;
pub mod plot;
pub mod room;
pub mod server;
pub mod sim;
pub mod vehicle;
#[cfg(feature = "video")]
pub mod video;

pub use camera::CameraConfig;
pub use expert::{Expert, ExpertParams};
pub use room::{Room, RoomSet, RoomSpec, Start};
pub use sim::{BatchCommand, FlightStatus, Observation, Sim, SimBatch, SimConfig, Trajectory};
pub use vehicle::{Control, Pose, Setpoint, VehicleParams};

//! Many expert flights on every core (`crossroom-sitl fly-expert`): each flight written as a
//! CSV trajectory, each room's flights drawn in top and side views (PNG).

use std::path::Path;
use std::sync::Mutex;

use crate::plot::{FlightPlot, plot_room, ramp};
use crate::room::{Room, Start};
use crate::sim::{Sim, SimConfig, SimError, Trajectory, fly_expert};

/// Errors of a fleet of flights.
#[derive(Debug, thiserror::Error)]
pub enum FleetError {
    /// A flight failed.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// A trajectory or a picture could not be written.
    #[error("writing {path}: {message}")]
    Write {
        /// The file.
        path: String,
        /// Why.
        message: String,
    },
    /// A worker thread panicked (a bug).
    #[error("a flight worker panicked")]
    WorkerPanicked,
}

/// The expert's flights from every start in every room.
#[derive(Debug, Clone)]
pub struct ExpertFleet {
    /// The rooms.
    pub rooms: Vec<Room>,
    /// The starts, each flown in every room.
    pub starts: Vec<Start>,
    /// The simulator (its expert's noise, if any).
    pub config: SimConfig,
    /// Seed of the expert's noise.
    pub seed: u64,
    /// Stop each flight after this many frames.
    pub max_frames: Option<u64>,
    /// Worker threads, each with its own simulator.
    pub workers: usize,
}

/// A start as the file names and the tables show it: `x+0.0_z1.5`.
pub fn start_label(s: &Start) -> String {
    format!("x{:+.1}_z{:.1}", s.x, s.z)
}

/// A room id as a file name (`rc1:3` → `rc1-3`).
fn file_stem(room: &Room) -> String {
    room.name.replace(':', "-")
}

impl ExpertFleet {
    /// Fly every (room, start), `workers` at a time, writing each flight to
    /// `out/ROOM-START.csv` as it lands and each room's views to `out/ROOM.png`; `flown()`
    /// after each flight. Returns each room's flights in the order of the starts.
    pub fn fly(&self, out: &Path, flown: &(dyn Fn() + Sync)) -> Result<Vec<Vec<Trajectory>>, FleetError> {
        let write_err = |path: &Path, e: &dyn std::fmt::Display| FleetError::Write {
            path: path.display().to_string(),
            message: e.to_string(),
        };
        std::fs::create_dir_all(out).map_err(|e| write_err(out, &e))?;
        let jobs: Vec<(usize, Start)> =
            (0..self.rooms.len()).flat_map(|r| self.starts.iter().map(move |s| (r, *s))).collect();
        let queue = Mutex::new(jobs.iter().enumerate());
        let results: Mutex<Vec<Option<Trajectory>>> = Mutex::new(vec![None; jobs.len()]);
        std::thread::scope(|scope| -> Result<(), FleetError> {
            let handles: Vec<_> = (0..self.workers.max(1))
                .map(|_| {
                    scope.spawn(|| -> Result<(), FleetError> {
                        let mut sim = Sim::new(self.config.clone())?;
                        loop {
                            let next = queue.lock().map_err(|_| FleetError::WorkerPanicked)?.next();
                            let Some((i, (r, start))) = next else { return Ok(()) };
                            let room = &self.rooms[*r];
                            let t = fly_expert(&mut sim, room.clone(), *start, self.seed, self.max_frames)?;
                            let csv = out.join(format!("{}-{}.csv", file_stem(room), start_label(start)));
                            crossroom_io::write_atomic(&csv, t.to_csv().as_bytes()).map_err(|e| write_err(&csv, &e))?;
                            flown();
                            results.lock().map_err(|_| FleetError::WorkerPanicked)?[i] = Some(t);
                        }
                    })
                })
                .collect();
            for h in handles {
                h.join().map_err(|_| FleetError::WorkerPanicked)??;
            }
            Ok(())
        })?;
        let mut results = results.into_inner().map_err(|_| FleetError::WorkerPanicked)?.into_iter();
        let mut rooms = Vec::with_capacity(self.rooms.len());
        for room in &self.rooms {
            let flights: Vec<Trajectory> = results.by_ref().take(self.starts.len()).flatten().collect();
            let n = flights.len().max(2) - 1;
            let plots: Vec<FlightPlot> = flights
                .iter()
                .enumerate()
                .map(|(k, t)| FlightPlot {
                    trajectory: t,
                    color: ramp(k as f32 / n as f32),
                    label: start_label(&t.start),
                })
                .collect();
            let png = out.join(format!("{}.png", file_stem(room)));
            plot_room(room, &plots, &png).map_err(|e| write_err(&png, &e))?;
            rooms.push(flights);
        }
        Ok(rooms)
    }
}

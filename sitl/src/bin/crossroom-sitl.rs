//! `crossroom-sitl`: fly the expert, render camera frames, print room specs, benchmark.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use crossroom_sitl::bench;
use crossroom_sitl::camera::CameraConfig;
use crossroom_sitl::camera::render::Renderer;
use crossroom_sitl::fleet::{ExpertFleet, start_label};
use crossroom_sitl::room::{Room, RoomSet, Start, resolve_room};
use crossroom_sitl::sim::{FlightStatus, Sim, SimConfig};
use indicatif::{ProgressBar, ProgressStyle};
use nalgebra::{UnitQuaternion, Vector3};

#[derive(Parser)]
#[command(name = "crossroom-sitl", version, about = "crossroom software-in-the-loop simulator")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Fly the expert through rooms; write trajectories (CSV) and top/side views (PNG).
    FlyExpert(FlyArgs),
    /// Render one camera frame (and optionally the expert's depth) at a pose to PNG.
    Render(RenderArgs),
    /// Print a room's spec as TOML (a starting point for your own rooms).
    Spec {
        /// Room id: rc1:N, rc2:N or a spec file.
        #[arg(long)]
        room: String,
    },
    /// Real-time factor of lockstep stepping with the camera rig and the expert's depth.
    Bench(BenchArgs),
    /// Be the autopilot + camera over MAVLink/UDP for one flight (the firmware flies it).
    Serve(ServeArgs),
}

#[derive(Args)]
struct ServeArgs {
    /// Room id: rc1:N, rc2:N or a spec file.
    #[arg(long, default_value = "rc1:0")]
    room: String,
    /// Seed used to resolve a spec file.
    #[arg(long, default_value_t = 0)]
    room_seed: u64,
    /// Start as X,Z (default: the test start 0,1.5).
    #[arg(long)]
    start: Option<String>,
    /// API/offboard port to bind (the firmware sends here).
    #[arg(long, default_value = "127.0.0.1:14540")]
    api: std::net::SocketAddr,
    /// Ground-station address to stream to (QGroundControl, MAVProxy, pymavlink listen on 14550).
    #[arg(long, default_value = "127.0.0.1:14550")]
    gcs: std::net::SocketAddr,
    /// Do not stream to a ground station.
    #[arg(long)]
    no_gcs: bool,
    /// Who may command the vehicle: SYSTEM or SYSTEM:COMPONENT ids, comma-separated (this
    /// vehicle's onboard computer and ground stations by default); others are ignored.
    #[arg(long, value_delimiter = ',', default_values_t = crossroom_sitl::server::DEFAULT_ALLOW)]
    allow: Vec<crossroom_sitl::server::Sender>,
    /// Bind the ground-station socket here (default: the API's interface, any port).
    #[arg(long)]
    gcs_bind: Option<std::net::SocketAddr>,
    /// MAVLink 2 signing key file (64 hexadecimal digits): frames that are unsigned, badly
    /// signed or replayed are dropped, and everything sent is signed.
    #[arg(long)]
    signing_key: Option<PathBuf>,
    /// lockstep (deterministic, the default) or realtime.
    #[arg(long, default_value = "lockstep")]
    clock: String,
    /// The autopilot emulated: px4 (OFFBOARD) or ardupilot (Copter, GUIDED).
    #[arg(long, default_value = "px4")]
    autopilot: crossroom_sitl::server::Autopilot,
    /// Start standing on the floor on the landing gear (at the start's x), so that the
    /// take-off and the landing are flown; a touchdown outside a landing, too fast or tilted,
    /// is a crash.
    #[arg(long)]
    start_on_ground: bool,
    /// Stream the camera as video instead of MAVLink ENCAPSULATED_DATA (feature `video`):
    /// udp:HOST:PORT (lossless RTP raw video, the receiving `crossroom-fw --camera` is
    /// printed) or gst:PIPELINE (any GStreamer sink pipeline fed by an appsrc).
    #[arg(long)]
    video_out: Option<String>,
    /// Lockstep: longest wait for the firmware's answer to a frame (ms).
    #[arg(long, default_value_t = 2000)]
    lockstep_timeout_ms: u64,
    /// Real time: added one-way latency (ms).
    #[arg(long, default_value_t = 0)]
    latency_ms: u64,
    /// Real time: probability of dropping each datagram, 0..1.
    #[arg(long, default_value_t = 0.0)]
    loss: f32,
    /// Real time: seed of the loss process.
    #[arg(long, default_value_t = 0)]
    fault_seed: u64,
    /// Offboard-loss failsafe timeout (ms), as PX4's COM_OF_LOSS_T.
    #[arg(long, default_value_t = 1000)]
    setpoint_timeout_ms: u64,
    /// Keep serving this long after the flight ended (s).
    #[arg(long, default_value_t = 2.0)]
    linger_s: f32,
    /// Stop after this much wall time in any case (s).
    #[arg(long)]
    max_wall_s: Option<f32>,
    /// Write the flight as CSV here.
    #[arg(long)]
    log: Option<PathBuf>,
    #[command(flatten)]
    camera: CameraArgs,
}

#[derive(Args)]
struct RoomSelect {
    /// Room ids: rc1:N, rc2:N or a .toml/.json spec file (repeatable).
    #[arg(long = "room")]
    rooms: Vec<String>,
    /// A whole set: rc1 or rc2.
    #[arg(long)]
    set: Option<String>,
    /// Seed used to resolve spec files.
    #[arg(long, default_value_t = 0)]
    room_seed: u64,
}

impl RoomSelect {
    fn resolve(&self) -> Result<Vec<Room>> {
        let mut rooms = Vec::new();
        if let Some(set) = &self.set {
            let set = RoomSet::parse(set).with_context(|| format!("unknown room set `{set}`: expected rc1 or rc2"))?;
            rooms.extend(set.rooms()?);
        }
        for id in &self.rooms {
            rooms.push(resolve_room(id, self.room_seed)?);
        }
        if rooms.is_empty() {
            bail!("no rooms selected: pass --room ID or --set rc1|rc2");
        }
        Ok(rooms)
    }
}

fn parse_floats<const N: usize>(s: &str, what: &str) -> Result<[f32; N]> {
    let v: Vec<f32> = s
        .split(',')
        .map(|p| p.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("{what} `{s}`: expected {N} comma-separated numbers"))?;
    let arr: [f32; N] = v.try_into().map_err(|_| anyhow::anyhow!("{what} `{s}`: expected {N} numbers"))?;
    if arr.iter().any(|x| !x.is_finite()) {
        bail!("{what} `{s}`: numbers must be finite");
    }
    Ok(arr)
}

#[derive(Args)]
struct FlyArgs {
    #[command(flatten)]
    select: RoomSelect,
    /// Fly from all six RC1 training starts (z ∈ {1, 2} × x ∈ {-0.5, 0, 0.5}).
    #[arg(long)]
    all_starts: bool,
    /// Start as X,Z (default: the test start 0,1.5).
    #[arg(long)]
    start: Option<String>,
    /// Seed of the expert's noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Switch the expert's Ornstein–Uhlenbeck noise off.
    #[arg(long)]
    no_noise: bool,
    /// Stop each flight after this many frames.
    #[arg(long)]
    max_frames: Option<u64>,
    /// Output directory.
    #[arg(long, default_value = "out/fly-expert")]
    out: PathBuf,
    /// Worker threads (default: all cores).
    #[arg(long)]
    jobs: Option<usize>,
}

#[derive(Args)]
struct RenderArgs {
    /// Room id: rc1:N, rc2:N or a spec file.
    #[arg(long)]
    room: String,
    /// Seed used to resolve a spec file.
    #[arg(long, default_value_t = 0)]
    room_seed: u64,
    /// Camera pose X,Y,Z,YAW_DEG (yaw 90 looks down the room, +y).
    #[arg(long, default_value = "0,-16,1.5,90")]
    pose: String,
    /// Output PNG (recovery cameras, if any, go to NAME-left.png / NAME-right.png).
    #[arg(long)]
    out: PathBuf,
    /// Also write the expert's depth image (grey, near = bright) to this PNG.
    #[arg(long)]
    depth_out: Option<PathBuf>,
    #[command(flatten)]
    camera: CameraArgs,
}

#[derive(Args)]
struct CameraArgs {
    /// Image width.
    #[arg(long, default_value_t = CameraConfig::default().width)]
    width: u32,
    /// Image height.
    #[arg(long, default_value_t = CameraConfig::default().height)]
    height: u32,
    /// Horizontal field of view (degrees).
    #[arg(long, default_value_t = CameraConfig::default().hfov_deg)]
    hfov: f32,
    /// Add left/right recovery cameras yawed by this many degrees.
    #[arg(long)]
    recovery: Option<f32>,
}

impl CameraArgs {
    fn config(&self) -> Result<CameraConfig> {
        let c = CameraConfig {
            width: self.width,
            height: self.height,
            hfov_deg: self.hfov,
            recovery_yaw_deg: self.recovery,
        };
        c.validate().map_err(anyhow::Error::msg)?;
        Ok(c)
    }
}

#[derive(Args)]
struct BenchArgs {
    /// Room id.
    #[arg(long, default_value = "rc1:9")]
    room: String,
    /// Simulated seconds per configuration (per environment with --batch).
    #[arg(long, default_value_t = 60.0)]
    seconds: f32,
    /// Step this many rooms in lockstep, rendered in one submit (a comma list, e.g.
    /// 1,4,16,64: one table row each), instead of one room at a time.
    #[arg(long, value_delimiter = ',')]
    batch: Vec<usize>,
    #[command(flatten)]
    camera: CameraArgs,
}

fn main() {
    crossroom_sitl::camera::render::quiet_headless_vulkan();
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::FlyExpert(a) => fly(a),
        Command::Render(a) => render(a),
        Command::Spec { room } => {
            let (spec, seed) = match room.split_once(':').and_then(|(s, i)| Some((RoomSet::parse(s)?, i.parse().ok()?)))
            {
                Some((set, idx)) => set.spec(idx)?,
                None => (crossroom_sitl::RoomSpec::load(Path::new(&room))?, 0),
            };
            crossroom_io::outln!("# {room}: resolve with seed {seed}\n{}", toml::to_string(&spec)?)?;
            Ok(())
        }
        Command::Bench(a) => bench(a),
        Command::Serve(a) => serve(a),
    }
}

fn fly(a: FlyArgs) -> Result<()> {
    let rooms = a.select.resolve()?;
    let starts: Vec<Start> = if a.all_starts {
        Start::rc1_training().to_vec()
    } else if let Some(s) = &a.start {
        let [x, z] = parse_floats::<2>(s, "--start")?;
        vec![Start { x, z, yaw_offset: 0.0 }]
    } else {
        vec![Start::TEST]
    };
    let mut config = SimConfig::default();
    if a.no_noise {
        config.expert.noise = None;
    }
    let fleet = ExpertFleet {
        rooms,
        starts,
        config,
        seed: a.seed,
        max_frames: a.max_frames,
        workers: a.jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
    };
    let bar = ProgressBar::new((fleet.rooms.len() * fleet.starts.len()) as u64).with_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} flights {elapsed} {msg}")
            .unwrap_or(ProgressStyle::default_bar()),
    );
    let flown = fleet.fly(&a.out, &|| bar.inc(1))?;
    bar.finish_and_clear();
    let (mut crossed, mut flights) = (0, 0);
    for (room, trajectories) in fleet.rooms.iter().zip(&flown) {
        for t in trajectories {
            crossed += (t.outcome() == FlightStatus::Crossed) as usize;
            flights += 1;
            crossroom_io::outln!(
                "{:8} {:12} {:>16} max_y {:6.2} frames {:4} digest {}",
                room.name,
                start_label(&t.start),
                format!("{:?}", t.outcome()).to_lowercase(),
                t.max_y(),
                t.rows.len(),
                &t.digest()[..16]
            )?;
        }
    }
    crossroom_io::outln!("plots and trajectories in {}", a.out.display())?;
    crossroom_io::outln!("{crossed}/{flights} crossed")?;
    if crossed != flights && a.max_frames.is_none() {
        std::process::exit(2);
    }
    Ok(())
}

fn render(a: RenderArgs) -> Result<()> {
    let room = resolve_room(&a.room, a.room_seed)?;
    let [x, y, z, yaw] = parse_floats::<4>(&a.pose, "--pose")?;
    let config = a.camera.config()?;
    let mut r = Renderer::new(config)?;
    r.set_room(&room)?;
    let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw.to_radians());
    let images = r.render([x, y, z], &rot)?;
    let stem = a.out.with_extension("");
    for (i, img) in images.iter().enumerate() {
        let path = match i {
            0 => a.out.clone(),
            1 => PathBuf::from(format!("{}-left.png", stem.display())),
            _ => PathBuf::from(format!("{}-right.png", stem.display())),
        };
        img.save_png(&path).with_context(|| format!("writing {}", path.display()))?;
        crossroom_io::outln!("wrote {} ({}x{}, {})", path.display(), img.width, img.height, r.adapter())?;
    }
    if let Some(dp) = a.depth_out {
        let cfg = SimConfig::default();
        let phys = crossroom_sitl::vehicle::Physics::new(
            &room,
            cfg.vehicle,
            cfg.physics_hz as f32,
            [x, y, z],
            yaw.to_radians(),
        );
        let cam = crossroom_sitl::camera::depth::DepthCamera::new(cfg.depth);
        let d = cam.capture(&phys, [x, y, z], &rot);
        d.to_grey().save_png(&dp).with_context(|| format!("writing {}", dp.display()))?;
        crossroom_io::outln!("wrote {} ({}x{} depth, range {})", dp.display(), d.width, d.height, d.range)?;
    }
    Ok(())
}

/// The server streaming its camera to `spec`.
#[cfg(feature = "video")]
fn with_video_out(
    server: crossroom_sitl::server::Server,
    spec: &str,
    cam: CameraConfig,
) -> Result<crossroom_sitl::server::Server> {
    let video = crossroom_sitl::video::VideoOut::open(spec, crossroom_sitl::SimConfig::default().camera_hz)?;
    eprintln!("crossroom-sitl: camera as video: {}", video.description());
    if let Some(rx) = video.receiver(cam.width, cam.height) {
        eprintln!("crossroom-sitl: fly it with: crossroom-fw --camera 'gst:{rx}'");
    }
    Ok(server.with_frame_sink(Box::new(video)))
}

/// Without the `video` feature there is no video stream.
#[cfg(not(feature = "video"))]
fn with_video_out(
    _: crossroom_sitl::server::Server,
    _: &str,
    _: CameraConfig,
) -> Result<crossroom_sitl::server::Server> {
    bail!("this crossroom-sitl was built without GStreamer: rebuild it with `--features video` for --video-out")
}

fn serve(a: ServeArgs) -> Result<()> {
    use crossroom_sitl::server::{ClockMode, ServeConfig, Server};
    use std::time::Duration;
    let room = resolve_room(&a.room, a.room_seed)?;
    let start = match &a.start {
        Some(s) => {
            let [x, z] = parse_floats::<2>(s, "--start")?;
            Start { x, z, yaw_offset: 0.0 }
        }
        None => Start::TEST,
    };
    let start = if a.start_on_ground { Start { z: 0.0, ..start } } else { start };
    if !(0.0..=1.0).contains(&a.loss) {
        bail!("--loss {} must lie in [0, 1]", a.loss);
    }
    let clock = match a.clock.as_str() {
        "lockstep" => ClockMode::Lockstep { timeout: Duration::from_millis(a.lockstep_timeout_ms) },
        "realtime" => {
            ClockMode::RealTime { latency: Duration::from_millis(a.latency_ms), loss: a.loss, seed: a.fault_seed }
        }
        other => bail!("--clock `{other}`: expected lockstep or realtime"),
    };
    let landing_gear = a.start_on_ground.then(crossroom_sitl::sim::LandingGear::default);
    let cam = a.camera.config()?;
    let sim = Sim::new(SimConfig { camera: Some(cam), landing_gear, ..SimConfig::default() })?;
    let config = ServeConfig {
        autopilot: a.autopilot,
        api: a.api,
        gcs: if a.no_gcs { None } else { Some(a.gcs) },
        clock,
        setpoint_timeout: Duration::from_millis(a.setpoint_timeout_ms),
        linger_after_end: Some(Duration::from_secs_f32(a.linger_s.max(0.0))),
        max_wall: a.max_wall_s.map(|s| Duration::from_secs_f32(s.max(0.0))),
        stop: None,
        allow: a.allow,
        gcs_bind: a.gcs_bind,
        signing_key: a.signing_key.as_deref().map(crossroom_firmware::link::signing::read_key_file).transpose()?,
    };
    let mut server = Server::bind(sim, config)?;
    if let Some(granted) = server.api_recv_buffer().filter(|&n| n < crossroom_sitl::server::API_RECV_BUFFER) {
        eprintln!(
            "note: the API socket's receive buffer is {granted} bytes, under the {} asked: the OS capped it \
             (Linux: net.core.rmem_max), so a flood of large datagrams can push out the firmware's frames",
            crossroom_sitl::server::API_RECV_BUFFER
        );
    }
    if let Some(spec) = &a.video_out {
        server = with_video_out(server, spec, cam)?;
    }
    eprintln!(
        "crossroom-sitl: {} autopilot 1/1 + camera 1/100 on {} ({}), room {}{}, ground station {}",
        a.autopilot,
        server.api_addr()?,
        a.clock,
        room.name,
        if a.start_on_ground { ", on the floor" } else { "" },
        if a.no_gcs { "off".to_string() } else { a.gcs.to_string() }
    );
    let out = server.run(room, start, 0)?;
    let t = &out.trajectory;
    if let Some(path) = &a.log {
        crossroom_io::write_atomic(path, t.to_csv().as_bytes())?;
    }
    crossroom_io::outln!("{out}")?;
    Ok(())
}

fn bench(a: BenchArgs) -> Result<()> {
    if !a.batch.is_empty() {
        return bench_batch(a);
    }
    let room = resolve_room(&a.room, 0)?;
    let base = a.camera.config()?;
    crossroom_io::outln!(
        "room {}, {}x{} RGB, {} simulated s per row, lockstep, one thread",
        room.name,
        base.width,
        base.height,
        a.seconds
    )?;
    for (name, camera) in bench::rigs(base) {
        let b = bench::bench_lockstep(&room, &SimConfig { camera, ..SimConfig::default() }, a.seconds)?;
        if let Some(adapter) = &b.adapter {
            crossroom_io::outln!("  adapter: {adapter}")?;
        }
        crossroom_io::outln!(
            "{name:24} {:8.1}x real time  ({:.3} ms per frame, {} frames)",
            b.real_time(),
            b.ms_per_frame(),
            b.frames
        )?;
    }
    Ok(())
}

/// `bench --batch`: N rooms in lockstep through a `SimBatch`, one and three RGB cameras,
/// with where the time went.
fn bench_batch(a: BenchArgs) -> Result<()> {
    let room = resolve_room(&a.room, 0)?;
    let base = a.camera.config()?;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    crossroom_io::outln!(
        "room {}, {}x{} RGB, {} simulated s per environment, lockstep, {cores} cores; ms per frame",
        room.name,
        base.width,
        base.height,
        a.seconds
    )?;
    crossroom_io::outln!(
        "{:24} {:>4} {:>9} {:>10} {:>9} {:>8} {:>8} {:>8} {:>8} {:>8}",
        "cameras",
        "N",
        "frames/s",
        "x realtime",
        "per core",
        "physics",
        "depth",
        "render",
        "readback",
        "rest"
    )?;
    for (name, camera) in bench::rigs(base).into_iter().skip(1) {
        let config = SimConfig { camera, ..SimConfig::default() };
        for &n in &a.batch {
            let b = bench::bench_batch(&room, &config, n, a.seconds)?;
            let rt = b.real_time();
            let per = |s: f64| s * 1e3 / b.timings.frames as f64;
            crossroom_io::outln!(
                "{name:24} {n:>4} {:>9.0} {:>9.1}x {:>8.1}x {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>8.3}",
                b.timings.frames as f64 / b.wall_s,
                rt,
                rt / cores as f64,
                per(b.timings.physics_s),
                per(b.timings.depth_s),
                per(b.timings.render_s),
                per(b.timings.readback_s),
                per(b.rest_s())
            )?;
        }
    }
    Ok(())
}

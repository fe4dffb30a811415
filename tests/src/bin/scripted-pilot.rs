//! `scripted-pilot`: flies the SITL over a MAVLink link with the firmware's link code and
//! the scripted controller of `crossroom_tests`. Prints one `pilot ...` summary line.

use std::time::Duration;

use anyhow::Result;
use clap::Parser;
use crossroom_firmware::host::open_link;

#[derive(Parser)]
#[command(about = "scripted MAVLink pilot for crossroom end-to-end tests")]
struct Args {
    /// udp:HOST:PORT or serial:DEVICE:BAUD.
    #[arg(long, default_value = "udp:127.0.0.1:14540")]
    link: String,
    /// Stop after answering this many frames.
    #[arg(long, default_value_t = u64::MAX)]
    max_frames: u64,
    /// Stop after this many seconds.
    #[arg(long, default_value_t = 120.0)]
    max_wall_s: f64,
}

fn main() -> Result<()> {
    let a = Args::parse();
    let mut link = open_link(&a.link, Duration::from_millis(2))?;
    let r = crossroom_tests::fly_over_link(link.as_mut(), a.max_frames, Duration::from_secs_f64(a.max_wall_s));
    println!(
        "pilot frames {} dropped {} answers {} bad_frames {} ended {}",
        r.frames, r.dropped, r.answers, r.bad_frames, r.flight_ended
    );
    Ok(())
}

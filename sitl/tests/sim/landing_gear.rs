//! The landing gear: standing on the floor, lifting off, landings that the vehicle
//! survives and touchdowns that are crashes.

use crossroom_sitl::room::{RoomSet, Start};
use crossroom_sitl::sim::{FlightStatus, LIFT_OFF_CLIMB, LandingGear, Observation, Sim, SimConfig};
use crossroom_sitl::vehicle::{Setpoint, Surface};

fn sim() -> Sim {
    Sim::new(SimConfig { landing_gear: Some(LandingGear::default()), ..SimConfig::default() }).expect("sim")
}

const ON_FLOOR: Start = Start { x: 0.0, z: 0.0, yaw_offset: 0.0 };

fn up(v: f32) -> Setpoint {
    Setpoint { up: v, ..Setpoint::default() }
}

/// Fly `sp` for `frames` camera frames; the last observation.
fn fly(s: &mut Sim, sp: Setpoint, frames: usize) -> Observation {
    let mut obs = None;
    for _ in 0..frames {
        obs = Some(s.step_setpoint(sp).expect("step"));
    }
    obs.expect("at least one frame")
}

#[test]
fn a_vehicle_on_its_gear_stays_on_the_floor_until_it_climbs() {
    let mut s = sim();
    let rest = s.config().rest_height().expect("gear");
    let obs = s.reset(RoomSet::Rc1.room(0).expect("room"), ON_FLOOR, 0).expect("reset");
    assert!(obs.on_ground && (obs.pose.position[2] - rest).abs() < 1e-6, "{:?}", obs.pose);
    // Idle, descending or creeping forward: it stays where it is while time passes.
    for sp in [Setpoint::default(), up(-1.0), Setpoint { forward: 1.0, up: LIFT_OFF_CLIMB, ..Setpoint::default() }] {
        let o = fly(&mut s, sp, 10);
        assert!(o.on_ground && o.status == FlightStatus::Flying, "{sp:?}: {:?}", o.status);
        assert_eq!(o.pose.position, obs.pose.position, "{sp:?}");
    }
    let o = fly(&mut s, up(0.8), 20);
    assert!(!o.on_ground && o.pose.position[2] > rest + 1.0, "climbed: {:?}", o.pose.position);
    assert_eq!(o.status, FlightStatus::Flying);
}

#[test]
fn a_gentle_touchdown_in_a_landing_lands_and_a_hard_or_unplanned_one_is_a_floor_crash() {
    for (descent, allowed, landed) in [(0.5, true, true), (0.7, true, true), (1.0, false, false)] {
        let mut s = sim();
        s.reset(RoomSet::Rc1.room(0).expect("room"), Start { z: 1.0, ..ON_FLOOR }, 0).expect("reset");
        s.set_touchdown_allowed(allowed);
        let o = fly(&mut s, up(-descent), 40);
        if landed {
            assert!(o.on_ground && o.status == FlightStatus::Flying, "descent {descent}: {:?}", o.status);
            let rest = s.config().rest_height().expect("gear");
            assert!((o.pose.position[2] - rest).abs() < 1e-6 && o.pose.velocity == [0.0; 3], "{:?}", o.pose);
        } else {
            assert_eq!(o.status, FlightStatus::Crashed(Surface::Floor), "a touchdown outside a landing");
        }
    }
    // Too fast for the gear: a vehicle falling at over 1 m/s goes through it.
    let gear = LandingGear { max_touchdown_speed: 0.3, ..LandingGear::default() };
    let mut s = Sim::new(SimConfig { landing_gear: Some(gear), ..SimConfig::default() }).expect("sim");
    s.reset(RoomSet::Rc1.room(0).expect("room"), Start { z: 1.0, ..ON_FLOOR }, 0).expect("reset");
    s.set_touchdown_allowed(true);
    let o = fly(&mut s, up(-0.7), 40);
    assert_eq!(o.status, FlightStatus::Crashed(Surface::Floor), "0.7 m/s onto gear rated 0.3 m/s");
}

#[test]
fn with_gear_the_flight_goes_on_after_the_verdict_and_without_it_stops() {
    for gear in [None, Some(LandingGear::default())] {
        let cfg = SimConfig { landing_gear: gear, time_limit_s: 1.0, ..SimConfig::default() };
        let mut s = Sim::new(cfg).expect("sim");
        s.reset(RoomSet::Rc1.room(0).expect("room"), Start::TEST, 0).expect("reset");
        let o = fly(&mut s, up(0.5), 10);
        assert_eq!(o.status, FlightStatus::TimedOut);
        let after = fly(&mut s, up(0.5), 5);
        assert_eq!(after.status, FlightStatus::TimedOut);
        let moved = after.pose.position[2] - o.pose.position[2];
        if gear.is_some() {
            assert!(moved > 0.2, "flies on to land: climbed {moved}");
        } else {
            assert_eq!(moved, 0.0, "frozen at the verdict");
        }
    }
}

#[test]
fn a_floor_start_needs_landing_gear() {
    let mut s = Sim::new(SimConfig::default()).expect("sim");
    let e = s.reset(RoomSet::Rc1.room(0).expect("room"), ON_FLOOR, 0).expect_err("no gear");
    assert!(e.to_string().contains("does not fit"), "{e}");
}

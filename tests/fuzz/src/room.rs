//! `room_spec`: the room-spec parser (TOML and JSON), its validation and the room it resolves
//! to, on raw text and on specs built from plausible values (so validation, not the TOML
//! syntax, is what most inputs exercise).
//!
//! Checked: no panic and no hang (obstacles are capped); a spec that validates survives a
//! TOML round trip unchanged; a room resolved from it has finite boxes inside the room and
//! finite waypoints. And the room lists every tool takes (`--rooms`: set names, ids and
//! ranges): no panic, at most `MAX_ROOMS` rooms, every id one that resolves.

use arbitrary::{Arbitrary, Unstructured};
use crossroom_sitl::room::{AppearanceMode, ObstacleSpec, Param, Room, RoomSpec, Side};

#[derive(Debug, Arbitrary)]
enum Input {
    Toml(String),
    Json(String),
    Built { spec: Spec, seeds: [u8; 2] },
    List(String),
}

/// A number: mostly on the scale of a room (centimetres in ±327 m), sometimes any f32.
#[derive(Debug, Arbitrary)]
enum Num {
    Cm(i16),
    Any(f32),
}

impl Num {
    fn get(&self) -> f32 {
        match self {
            Num::Cm(c) => *c as f32 / 100.0,
            Num::Any(v) => *v,
        }
    }
}

#[derive(Debug, Arbitrary)]
enum P {
    Value(Num),
    Range(Num, Num),
    OneOf(Vec<Num>),
}

impl P {
    fn get(&self) -> Param {
        match self {
            P::Value(v) => Param::Value(v.get()),
            P::Range(a, b) => Param::Range { min: a.get(), max: b.get() },
            P::OneOf(v) => Param::OneOf { one_of: v.iter().map(Num::get).collect() },
        }
    }
}

#[derive(Debug, Arbitrary)]
enum Ob {
    Block(P, P, P),
    Wall(P, P, u8, P),
    Overhang(P, P, P),
}

#[derive(Debug, Arbitrary)]
struct Spec {
    sizes: [Option<Num>; 5],
    shuffle_order: bool,
    varied: bool,
    obstacles: Vec<Ob>,
}

impl Spec {
    fn get(&self) -> RoomSpec {
        let d = [20.0, 40.0, 4.0, -16.0, 16.0];
        let v: Vec<f32> = self.sizes.iter().zip(d).map(|(s, d)| s.as_ref().map_or(d, Num::get)).collect();
        RoomSpec {
            name: String::new(),
            width: v[0],
            length: v[1],
            height: v[2],
            start_y: v[3],
            goal_y: v[4],
            shuffle_order: self.shuffle_order,
            appearance: if self.varied { AppearanceMode::Varied } else { AppearanceMode::Fixed },
            obstacles: self
                .obstacles
                .iter()
                .map(|o| match o {
                    Ob::Block(y, h, d) => ObstacleSpec::Block { y: y.get(), height: h.get(), depth: d.get() },
                    Ob::Wall(y, o, s, t) => ObstacleSpec::Wall {
                        y: y.get(),
                        opening: o.get(),
                        side: [Side::Left, Side::Right, Side::Random][*s as usize % 3],
                        thickness: t.get(),
                    },
                    Ob::Overhang(y, c, d) => ObstacleSpec::Overhang { y: y.get(), clearance: c.get(), depth: d.get() },
                })
                .collect(),
        }
    }
}

/// A resolved room's geometry is finite and inside the room.
fn check_room(spec: &RoomSpec, seed: u64) {
    let Ok(room) = Room::from_spec(spec, seed) else { return };
    let (hw, hl) = (spec.width / 2.0, spec.length / 2.0);
    for (b, _) in room.boxes() {
        assert!(b.min.iter().chain(&b.max).all(|v| v.is_finite()), "finite box {b:?} of {spec:?}");
    }
    for o in &room.obstacles {
        let b = o.aabb;
        assert!(b.min[0] >= -hw && b.max[0] <= hw, "obstacle {b:?} inside the room's width ({spec:?})");
        assert!(b.min[1] >= -hl && b.max[1] <= hl, "obstacle {b:?} inside the room's length ({spec:?})");
        assert!(b.min[2] >= 0.0 && b.max[2] <= spec.height, "obstacle {b:?} between floor and ceiling ({spec:?})");
    }
    for w in room.waypoints() {
        assert!(
            w.x.is_finite() && w.y.is_finite() && w.z.is_none_or(f32::is_finite),
            "finite waypoint {w:?} of {spec:?}"
        );
    }
}

/// The target.
pub fn run(data: &[u8]) {
    let Ok(input) = Input::arbitrary_take_rest(Unstructured::new(data)) else { return };
    match input {
        Input::Toml(text) => {
            if let Ok(spec) = RoomSpec::from_toml(&text, "fuzz.toml") {
                check_room(&spec, 0);
            }
        }
        Input::Json(text) => {
            if let Ok(spec) = RoomSpec::from_json(&text, "fuzz.json") {
                check_room(&spec, 0);
            }
        }
        // File names are left out: a list naming files would read this machine's.
        Input::List(text) if !text.contains(['.', '/', '\\']) => {
            if let Ok(ids) = crossroom_tools::rooms::room_list(&text) {
                assert!(!ids.is_empty() && ids.len() as u64 <= crossroom_tools::rooms::MAX_ROOMS, "{text}");
            }
        }
        Input::List(_) => {}
        Input::Built { spec, seeds } => {
            let spec = spec.get();
            if spec.validate().is_err() {
                return;
            }
            let text = toml::to_string(&spec).expect("a valid spec serialises");
            let back = RoomSpec::from_toml(&text, "round-trip.toml").expect("a valid spec parses back");
            assert_eq!(back, spec, "a TOML round trip keeps the spec:\n{text}");
            for s in seeds {
                check_room(&spec, s as u64);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Built specs can be valid: the defaults with the paper's three obstacles validate.
    #[test]
    fn a_built_spec_of_plausible_values_validates() {
        let spec = Spec {
            sizes: [None, None, None, None, None],
            shuffle_order: true,
            varied: true,
            obstacles: vec![
                Ob::Block(P::Value(Num::Cm(-900)), P::Range(Num::Cm(75), Num::Cm(150)), P::Value(Num::Cm(100))),
                Ob::Wall(P::Value(Num::Cm(0)), P::Value(Num::Cm(600)), 2, P::Value(Num::Cm(40))),
                Ob::Overhang(
                    P::Value(Num::Cm(900)),
                    P::OneOf(vec![Num::Cm(125), Num::Cm(150)]),
                    P::Value(Num::Cm(200)),
                ),
            ],
        };
        spec.get().validate().expect("valid");
    }
}

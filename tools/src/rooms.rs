//! Named room sets, as every tool that takes rooms reads them, and the reserved sets that
//! keep scores honest: `rc2-val` (rc2:2000–2049) and, since session 37, `rc2-val2`
//! (rc2:9000–9099), on which every choice is made, and `rc2-test100` (rc2:3000–3099), flown
//! once per shipped policy. Recording, training and DAgger refuse their rooms
//! ([`refuse_held_out`]); evaluation flies them.

use crossroom_sitl::room::{RoomSet, rc2_group, resolve_room};

/// A room list that does not name rooms.
#[derive(Debug, thiserror::Error)]
pub enum RoomsError {
    /// Nothing named.
    #[error("`{0}` names no room")]
    Empty(String),
    /// A reserved room where a step would train on it.
    #[error(
        "{step} refuses {id}: it is in {set}, the rooms kept for {purpose}; nothing records, trains or runs DAgger on them"
    )]
    HeldOut {
        /// The step (`record`, `train`, `dagger`).
        step: &'static str,
        /// The room.
        id: String,
        /// `rc2-val` or `rc2-test100`.
        set: &'static str,
        /// What the set is for.
        purpose: &'static str,
    },
    /// An id that is no room.
    #[error("room {id}: {message}")]
    Unknown {
        /// The id.
        id: String,
        /// Why.
        message: String,
    },
}

/// The room ids of `s`, a comma list of set names (`rc1`, `rc2`, `rc2-known`, `rc2-dagger`,
/// `rc2-unknown`, `rc2-val`, `rc2-val2`, `rc2-test100`), ids and inclusive ranges
/// (`rc1:4,rc2:12,my-room.toml`, `rc2:9000-9099`, `rc2-val,rc2-val2`). Every id is resolved,
/// so a bad one is an error naming it.
pub fn room_list(s: &str) -> Result<Vec<String>, RoomsError> {
    let mut ids = Vec::new();
    for x in s.split(',').map(str::trim).filter(|x| !x.is_empty()) {
        let set: Option<Vec<String>> = match x {
            "rc1" => Some((0..RoomSet::Rc1.len()).map(|i| format!("rc1:{i}")).collect()),
            "rc2" => Some((0..RoomSet::Rc2.len()).map(|i| format!("rc2:{i}")).collect()),
            "rc2-known" => Some(rc2_group::TRAINING.map(|i| format!("rc2:{i}")).collect()),
            "rc2-dagger" => Some(rc2_group::DAGGER.map(|i| format!("rc2:{i}")).collect()),
            "rc2-unknown" => Some(rc2_group::UNKNOWN.map(|i| format!("rc2:{i}")).collect()),
            "rc2-val" => Some(rc2_group::VALIDATION.map(|i| format!("rc2:{i}")).collect()),
            "rc2-val2" => Some(rc2_group::VALIDATION2.map(|i| format!("rc2:{i}")).collect()),
            "rc2-test100" => Some(rc2_group::TEST.map(|i| format!("rc2:{i}")).collect()),
            _ => None,
        };
        let range = if set.is_some() { None } else { range(x)? };
        let more = match (&set, range) {
            (Some(set), _) => set.len() as u64,
            (None, Some((_, a, b))) => b - a + 1,
            (None, None) => 1,
        };
        if ids.len() as u64 + more > MAX_ROOMS {
            let message = format!("a room list names at most {MAX_ROOMS} rooms");
            return Err(RoomsError::Unknown { id: x.into(), message });
        }
        match (set, range) {
            (Some(set), _) => ids.extend(set),
            (None, Some((set, a, b))) => ids.extend((a..=b).map(|i| format!("{set}:{i}"))),
            (None, None) => ids.push(x.to_string()),
        }
    }
    if ids.is_empty() {
        return Err(RoomsError::Empty(s.into()));
    }
    for id in &ids {
        resolve_room(id, 0).map_err(|e| RoomsError::Unknown { id: id.clone(), message: e.to_string() })?;
    }
    Ok(ids)
}

/// Most rooms a list names, its ranges and sets included: far above any evaluation, so a
/// typo (`rc2:1-99999999`) is an error rather than a long list.
pub const MAX_ROOMS: u64 = 10_000;

/// `SET:A-B` (a set of procedural rooms, `rc1` or `rc2`, and A ≤ B) as its parts; `None`
/// for anything else (an id, a file name with a dash in it).
fn range(x: &str) -> Result<Option<(&str, u64, u64)>, RoomsError> {
    let Some((set, rest)) = x.split_once(':').filter(|(s, _)| matches!(s.to_ascii_lowercase().as_str(), "rc1" | "rc2"))
    else {
        return Ok(None);
    };
    let Some((a, b)) = rest.split_once('-') else { return Ok(None) };
    let (Ok(a), Ok(b)) = (a.parse::<u64>(), b.parse::<u64>()) else { return Ok(None) };
    if a > b || b - a >= MAX_ROOMS {
        let message = format!("a range runs from its first room to its last, at most {MAX_ROOMS} rooms");
        return Err(RoomsError::Unknown { id: x.into(), message });
    }
    Ok(Some((set, a, b)))
}

/// Refuse, for `step`, any of `ids` in `rc2-val` or `rc2-test100` (looks and mirrored copies
/// of them included).
pub fn refuse_held_out<'a>(ids: impl IntoIterator<Item = &'a str>, step: &'static str) -> Result<(), RoomsError> {
    for id in ids {
        if let Some(set) = rc2_group::held_out(id) {
            let purpose = if set == "rc2-val" {
                "choosing epochs, iterations, settings and the shipped checkpoint (rc2:2000–2049)"
            } else if set == "rc2-val2" {
                "choosing, beside rc2-val (rc2:9000–9099)"
            } else {
                "scoring shipped policies once (rc2:3000–3099)"
            };
            return Err(RoomsError::HeldOut { step, id: id.into(), set, purpose });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_reserved_sets_are_named_and_refused_for_training() {
        let val = room_list("rc2-val").expect("rc2-val");
        let test = room_list("rc2-test100").expect("rc2-test100");
        assert_eq!((val.len(), test.len()), (50, 100));
        assert_eq!((val[0].as_str(), test[99].as_str()), ("rc2:2000", "rc2:3099"));
        for id in
            ["rc2:2000", "rc2:2049", "rc2:3000", "rc2:3099", "rc2:2003+look7", "rc2:3050+mirror+look2", "RC2:02001"]
        {
            let e = refuse_held_out([id], "record").expect_err(id);
            assert!(e.to_string().contains(id) && e.to_string().contains("record refuses"), "{e}");
        }
        let e = refuse_held_out(["rc2:1", "rc2:2010"], "train").expect_err("rc2:2010");
        assert!(e.to_string().contains("rc2-val"), "{e}");
        let e = refuse_held_out(["rc2:3001"], "dagger").expect_err("rc2:3001");
        assert!(e.to_string().contains("rc2-test100"), "{e}");
        let val2 = room_list("rc2-val2").expect("rc2-val2");
        assert_eq!((val2.len(), val2[0].as_str(), val2[99].as_str()), (100, "rc2:9000", "rc2:9099"));
        let e = refuse_held_out(["rc2:9099+look2"], "train").expect_err("rc2:9099");
        assert!(e.to_string().contains("rc2-val2"), "{e}");
        // Their neighbours, the paper's rooms and RC1 are anyone's.
        refuse_held_out(
            ["rc2:1999", "rc2:2050", "rc2:2999", "rc2:3100", "rc2:8999", "rc2:9100", "rc2:12", "rc1:3", "rc2:40+look3"],
            "train",
        )
        .expect("not reserved");
    }

    #[test]
    fn a_range_names_its_rooms_and_a_bad_one_is_an_error_naming_it() {
        let ids = room_list("rc2:9000-9099").expect("a range");
        assert_eq!((ids.len(), ids[0].as_str(), ids[99].as_str()), (100, "rc2:9000", "rc2:9099"));
        assert_eq!(room_list("rc1:2, rc2:5-6").expect("mixed"), ["rc1:2", "rc2:5", "rc2:6"]);
        let both = room_list("rc2-val,rc2-val2").expect("two sets");
        assert_eq!((both.len(), both[50].as_str()), (150, "rc2:9000"));
        // Reversed, too long, and past RC1's last room (the error names the room).
        for (bad, named) in [("rc2:9-3", "rc2:9-3"), ("rc2:0-10000", "rc2:0-10000"), ("rc1:17-18", "rc1:18")] {
            let e = room_list(bad).expect_err(bad);
            assert!(e.to_string().contains(named), "{bad}: {e}");
        }
        // The cap holds for the list, not only for each range.
        let e = room_list("rc2:0-5999,rc2:6000-9999,rc2:10000").expect_err("10 001 rooms");
        assert!(e.to_string().contains("at most 10000 rooms"), "{e}");
        // Ranges expand before the reserved rooms are checked.
        let ids = room_list("rc2:2990-3010").expect("a range over rc2-test100's first rooms");
        assert!(refuse_held_out(ids.iter().map(String::as_str), "record").is_err());
    }
}

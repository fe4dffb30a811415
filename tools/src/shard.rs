//! Splitting independent work across processes or machines (a Slurm job array) and joining
//! the parts: `--shard K/N` takes every N-th room from the K-th (K counts from 0, as
//! `SLURM_ARRAY_TASK_ID` does), writes its flights as one part file (atomically), and
//! `crossroom merge` joins the N parts into what one process would have written. A shard
//! that died leaves no part (or its earlier one) and is rerun by itself; the same shard of
//! the same run gives the same part, flight for flight (lockstep, seeded).

use std::path::{Path, PathBuf};
use std::str::FromStr;

use crossroom_sitl::room::Start;
use crossroom_sitl::sim::Trajectory;
use serde::{Deserialize, Serialize};

use crate::eval::FlightEval;

/// One of `count` shards, `index` in `0..count` (checked on parsing and on reading a part
/// file: a part cannot name a shard outside its set).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "ShardFields")]
pub struct Shard {
    /// Which shard (from 0).
    pub index: usize,
    /// How many.
    pub count: usize,
}

/// A [`Shard`] as a file holds it, before its bounds are checked.
#[derive(Deserialize)]
struct ShardFields {
    index: usize,
    count: usize,
}

impl TryFrom<ShardFields> for Shard {
    type Error = String;
    fn try_from(f: ShardFields) -> Result<Self, String> {
        format!("{}/{}", f.index, f.count).parse()
    }
}

impl FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("shard `{s}`: expected K/N with 0 ≤ K < N ≤ 10000 (e.g. 0/4; K counts from 0)");
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) =
            (k.trim().parse::<usize>().map_err(|_| bad())?, n.trim().parse::<usize>().map_err(|_| bad())?);
        if count == 0 || count > 10_000 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl Shard {
    /// The positions (into a list of `n` items) this shard takes: every `count`-th from
    /// `index`, so that long and short rooms spread over the shards.
    pub fn positions(&self, n: usize) -> Vec<usize> {
        (self.index..n).step_by(self.count).collect()
    }

    /// Whether position `i` is this shard's.
    pub fn takes(&self, i: usize) -> bool {
        i % self.count == self.index
    }

    /// The positions `shard` takes of `n` items: all of them without a shard.
    pub fn positions_of(shard: Option<Shard>, n: usize) -> Vec<usize> {
        shard.map_or_else(|| (0..n).collect(), |s| s.positions(n))
    }

    /// The eval part file of this shard in `dir`.
    pub fn part_path(&self, dir: &Path) -> PathBuf {
        self.part_file(dir, EVAL_PART_PREFIX)
    }

    /// The part file of this shard of step `prefix` (`eval`, `record`, `features`, `rgb`,
    /// `rollout`) in `dir`: `dir/parts/PREFIX-KKKKK-of-NNNNN.json`.
    pub fn part_file(&self, dir: &Path, prefix: &str) -> PathBuf {
        dir.join("parts").join(format!("{prefix}-{:05}-of-{:05}.json", self.index, self.count))
    }
}

/// A shard's output file of one step: typed and versioned (`kind`, `schema`), written
/// atomically under `DIR/parts/`, and joined by [`load_parts`] once every shard's is there.
pub trait Part: Serialize + serde::de::DeserializeOwned {
    /// What the file says it holds.
    const KIND: &'static str;
    /// The format's version.
    const SCHEMA: u32;
    /// The `kind` the file holds.
    fn kind(&self) -> &str;
    /// The `schema` the file holds.
    fn schema(&self) -> u32;
    /// Which shard wrote it.
    fn shard(&self) -> Shard;
    /// Its file names' prefix (`parts/PREFIX-K-of-N.json`): the step that wrote it.
    fn prefix(&self) -> &str;

    /// Write atomically to its place under `dir`.
    fn save(&self, dir: &Path) -> anyhow::Result<PathBuf> {
        let path = self.shard().part_file(dir, self.prefix());
        if let Some(p) = path.parent() {
            std::fs::create_dir_all(p)?;
        }
        crossroom_io::write_atomic(&path, serde_json::to_string(self)?.as_bytes())?;
        Ok(path)
    }

    /// Read and check a part file.
    fn load(path: &Path) -> anyhow::Result<Self> {
        use anyhow::Context;
        let bytes = crossroom_io::read_capped(path, 4 << 30).with_context(|| format!("reading {}", path.display()))?;
        let part: Self = serde_json::from_slice(&bytes)
            .with_context(|| format!("{}: not a {} of schema {}", path.display(), Self::KIND, Self::SCHEMA))?;
        if part.kind() != Self::KIND || part.schema() != Self::SCHEMA {
            anyhow::bail!(
                "{}: a `{}` of schema {}, expected `{}` of schema {}",
                path.display(),
                part.kind(),
                part.schema(),
                Self::KIND,
                Self::SCHEMA
            );
        }
        Ok(part)
    }
}

/// `impl Part` for a part struct with `kind`, `schema` and `shard` fields: its kind, schema
/// and file prefix (`|part| expr`).
macro_rules! impl_part {
    ($t:ty, $kind:expr, $schema:expr, |$p:ident| $prefix:expr) => {
        impl $crate::shard::Part for $t {
            const KIND: &'static str = $kind;
            const SCHEMA: u32 = $schema;
            fn kind(&self) -> &str {
                &self.kind
            }
            fn schema(&self) -> u32 {
                self.schema
            }
            fn shard(&self) -> $crate::shard::Shard {
                self.shard
            }
            fn prefix(&self) -> &str {
                let $p = self;
                $prefix
            }
        }
    };
}
pub(crate) use impl_part;

/// Whether any shard of step `prefix` wrote a part under `dir/parts/`.
pub fn has_parts(dir: &Path, prefix: &str) -> bool {
    let prefix = format!("{prefix}-");
    std::fs::read_dir(dir.join("parts")).is_ok_and(|entries| {
        entries.filter_map(|e| e.ok()).any(|e| e.file_name().to_str().is_some_and(|n| n.starts_with(&prefix)))
    })
}

/// Every part of kind `P` written by step `prefix` under `dir/parts/`, in shard order: `None` when there is none;
/// an error when one is missing (naming each missing shard and how to rerun it), when two
/// disagree on the shard count, or when a file is not such a part.
pub fn load_parts<P: Part>(dir: &Path, prefix: &str) -> anyhow::Result<Option<Vec<P>>> {
    use anyhow::bail;
    let parts_dir = dir.join("parts");
    let Ok(entries) = std::fs::read_dir(&parts_dir) else { return Ok(None) };
    let step = prefix;
    let prefix = format!("{prefix}-");
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with(&prefix) && n.ends_with(".json"))
        })
        .collect();
    files.sort();
    let Some(first) = files.first() else { return Ok(None) };
    let count = P::load(first)?.shard().count;
    let mut parts: Vec<Option<P>> = (0..count).map(|_| None).collect();
    for f in &files {
        let p = P::load(f)?;
        let s = p.shard();
        if s.count != count {
            bail!("{} is shard {s}, {} one of {count}: parts of two runs are mixed", f.display(), first.display());
        }
        if f.as_path() != s.part_file(dir, step) || p.prefix() != step {
            bail!("{} holds shard {s}: its file name says otherwise", f.display());
        }
        parts[s.index] = Some(p);
    }
    let missing: Vec<String> =
        parts.iter().enumerate().filter(|(_, p)| p.is_none()).map(|(k, _)| format!("{k}/{count}")).collect();
    if !missing.is_empty() {
        bail!(
            "{} of {count} {} parts missing in {}: shard {} (rerun each with --shard K/N and the same arguments)",
            missing.len(),
            step,
            parts_dir.display(),
            missing.join(", ")
        );
    }
    Ok(Some(parts.into_iter().flatten().collect()))
}

/// The eval parts' file names' prefix.
pub const EVAL_PART_PREFIX: &str = "eval";
/// What a part holds, so that a reader need not guess.
pub const EVAL_PART_KIND: &str = "crossroom eval part";
/// The part format's version.
pub const EVAL_PART_SCHEMA: u32 = 1;

/// One flight of a part, at its position in the run's room list.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PartFlight {
    /// Position in the room list.
    pub position: usize,
    /// Room id.
    pub room: String,
    /// The student's flight.
    pub trajectory: Trajectory,
    /// The expert's control at every frame.
    pub expert: Vec<[f32; 6]>,
    /// The student's output at every frame.
    pub student: Vec<[f32; 6]>,
}

impl PartFlight {
    /// The flight as an evaluation reads it.
    pub fn to_flight(&self) -> FlightEval {
        FlightEval {
            room: self.room.clone(),
            trajectory: self.trajectory.clone(),
            expert: self.expert.clone(),
            student: self.student.clone(),
        }
    }
}

/// One policy's flights in a part.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PartPolicy {
    /// The policy's file name.
    pub name: String,
    /// Its path as given.
    pub path: PathBuf,
    /// Its flights, in room order.
    pub flights: Vec<PartFlight>,
    /// Wall time of this shard's flights (s).
    pub wall_s: f64,
}

/// A shard's output: `parts/eval-KKKKK-of-NNNNN.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalPart {
    /// [`EVAL_PART_KIND`].
    pub kind: String,
    /// [`EVAL_PART_SCHEMA`].
    pub schema: u32,
    /// Which shard.
    pub shard: Shard,
    /// The run's room list, whole (every part of one run has the same).
    pub rooms: Vec<String>,
    /// The rooms as given (`rc1`, `rc2-val`, …), for titles and cards.
    pub rooms_spec: String,
    /// Start of every flight, x and z.
    pub start: [f32; 2],
    /// Through the full stack, not in process.
    pub full_stack: bool,
    /// The policies, in the order given.
    pub policies: Vec<PartPolicy>,
    /// The machine it ran on.
    pub machine: String,
}

impl EvalPart {
    /// Flights of the shard as a part.
    pub fn flights(flights: &[FlightEval], positions: &[usize]) -> Vec<PartFlight> {
        flights
            .iter()
            .zip(positions)
            .map(|(f, &position)| PartFlight {
                position,
                room: f.room.clone(),
                trajectory: f.trajectory.clone(),
                expert: f.expert.clone(),
                student: f.student.clone(),
            })
            .collect()
    }
}

impl_part!(EvalPart, EVAL_PART_KIND, EVAL_PART_SCHEMA, |_p| EVAL_PART_PREFIX);

/// The start as a part records it.
pub fn start_of(part: &EvalPart) -> Start {
    Start { x: part.start[0], z: part.start[1], ..Start::TEST }
}

/// One policy's flights joined from every part (its description, its flights in room order).
pub type JoinedPolicy = (PartPolicy, Vec<FlightEval>);

/// Join the parts under `dir/parts/` into each policy's flights in room order; the parts'
/// shared description (rooms, start, policies) comes back in the first part. Refuses a set
/// with a part missing (and names it), parts of different runs, or a flight twice.
pub fn join_eval_parts(dir: &Path) -> anyhow::Result<(EvalPart, Vec<JoinedPolicy>)> {
    use anyhow::bail;
    let Some(parts) = load_parts::<EvalPart>(dir, EVAL_PART_PREFIX)? else {
        bail!("{}: no eval parts (no shard has written one here)", dir.join("parts").display())
    };
    let head = parts[0].clone();
    for p in &parts {
        let same_run = p.rooms == head.rooms
            && p.start == head.start
            && p.full_stack == head.full_stack
            && p.policies.iter().map(|q| &q.path).eq(head.policies.iter().map(|q| &q.path));
        if !same_run {
            bail!(
                "shard {} is a part of another run than shard {} (rooms, start or policies differ)",
                p.shard,
                head.shard
            );
        }
    }
    let n = head.rooms.len();
    let mut out = Vec::new();
    for (i, policy) in head.policies.iter().enumerate() {
        let mut slots: Vec<Option<FlightEval>> = vec![None; n];
        let mut wall_s = 0.0;
        for p in &parts {
            let pp = &p.policies[i];
            wall_s += pp.wall_s;
            for f in &pp.flights {
                if f.position >= n || head.rooms[f.position] != f.room {
                    bail!("shard {}: flight {} ({}) is not the run's room there", p.shard, f.position, f.room);
                }
                if slots[f.position].is_some() {
                    bail!("room {} ({}) flown by two shards", f.position, f.room);
                }
                slots[f.position] = Some(f.to_flight());
            }
        }
        let unflown: Vec<&str> =
            slots.iter().zip(&head.rooms).filter(|(s, _)| s.is_none()).map(|(_, r)| r.as_str()).collect();
        if !unflown.is_empty() {
            bail!("{}: rooms {} not in any part", policy.name, unflown.join(", "));
        }
        out.push((PartPolicy { wall_s, flights: Vec::new(), ..policy.clone() }, slots.into_iter().flatten().collect()));
    }
    Ok((head, out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_parse_and_cover_every_room_once() {
        assert_eq!("1/4".parse::<Shard>(), Ok(Shard { index: 1, count: 4 }));
        for bad in ["4/4", "1", "a/2", "0/0", "-1/3", "1/4/2", "0/20000"] {
            assert!(bad.parse::<Shard>().expect_err(bad).contains(bad), "{bad}");
        }
        let n = 11;
        let mut seen = vec![0; n];
        for k in 0..4 {
            for p in (Shard { index: k, count: 4 }).positions(n) {
                seen[p] += 1;
            }
        }
        assert!(seen.iter().all(|&c| c == 1), "{seen:?}");
        assert!(Shard { index: 3, count: 5 }.positions(2).is_empty(), "more shards than rooms: an empty part");
        // A part file cannot name a shard outside its set.
        assert!(serde_json::from_str::<Shard>(r#"{"index":5,"count":4}"#).is_err());
        assert!(serde_json::from_str::<Shard>(r#"{"index":0,"count":0}"#).is_err());
        assert_eq!(serde_json::from_str::<Shard>(r#"{"index":1,"count":4}"#).ok(), Some(Shard { index: 1, count: 4 }));
    }
}

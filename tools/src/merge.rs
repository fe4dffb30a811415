//! `crossroom merge DIR`: join whatever shards left under `DIR/parts/` into what one process
//! would have written in `DIR` — a recording's manifest, a featurisation's index, an
//! evaluation's metrics, flights and figure. (DAgger's rollout parts are joined by the
//! `crossroom dagger` run that reaches their iteration.)

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};

use crate::eval::PolicyFlights;
use crate::shard::{EVAL_PART_PREFIX, has_parts};

/// What a merge wrote.
#[derive(Debug, Clone, Default)]
pub struct Merged {
    /// The recording's manifest, when `DIR` held record parts.
    pub manifest: Option<PathBuf>,
    /// Featurisation indexes (`features.json`, `rgb.json`).
    pub indexes: Vec<PathBuf>,
    /// The evaluation's policies, when `DIR` held eval parts.
    pub eval: Vec<PolicyFlights>,
}

impl std::fmt::Display for Merged {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if let Some(m) = &self.manifest {
            writeln!(f, "manifest: {}", m.display())?;
        }
        for i in &self.indexes {
            writeln!(f, "index: {}", i.display())?;
        }
        for p in &self.eval {
            writeln!(f, "{}:\n{}", p.name, p.table.trim_end())?;
        }
        Ok(())
    }
}

/// Join every kind of part in `dir` (a recording first: its manifest is what the
/// featurisation parts were made from). Refuses a directory with no parts, and any
/// incomplete set, naming its missing shards.
pub fn merge(dir: &Path) -> Result<Merged> {
    let mut out = Merged::default();
    if crate::record::merge_record(dir)?.is_some() {
        out.manifest = Some(crate::dataset::Manifest::path(dir));
    }
    out.indexes = crate::features::merge_features(dir)?;
    if has_parts(dir, EVAL_PART_PREFIX) {
        out.eval = crate::eval::merge_eval(dir)?;
    }
    if out.manifest.is_none() && out.indexes.is_empty() && out.eval.is_empty() {
        bail!("{}: no parts to merge (shards write them under parts/ with --shard K/N)", dir.join("parts").display());
    }
    Ok(out)
}

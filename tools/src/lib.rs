//! crossroom-tools: the offline side of crossroom. Today: recording expert data sets
//! ([`record`]) in the data-set format ([`dataset`]) and featurising them ([`features`]). Features, training, export, quantize,
//! eval and DAgger arrive with their issues.

pub mod dataset;
pub mod features;
pub mod record;

//! crossroom tools: record expert data sets, featurise them, train and export the control
//! networks, quantise them for the firmware, and evaluate them in flight.

pub mod augment;
pub mod dagger;
pub mod dataset;
pub mod eval;
pub mod features;
pub mod quantize;
pub mod record;
pub mod training;

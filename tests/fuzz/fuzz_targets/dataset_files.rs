//! libFuzzer entry point of [`crossroom_fuzz::dataset`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| crossroom_fuzz::dataset::run(data));

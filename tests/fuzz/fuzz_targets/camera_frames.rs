//! libFuzzer entry point of [`crossroom_fuzz::camera`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| crossroom_fuzz::camera::run(data));

//! libFuzzer entry point of [`crossroom_fuzz::room`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| crossroom_fuzz::room::run(data));

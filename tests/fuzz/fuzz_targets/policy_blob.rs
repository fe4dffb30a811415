//! libFuzzer entry point of [`crossroom_fuzz::blob`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| crossroom_fuzz::blob::run(data));

//! libFuzzer entry point of [`crossroom_fuzz::mavlink`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| crossroom_fuzz::mavlink::run(data));

//! libFuzzer entry point of [`crossroom_fuzz::onnx`].
#![no_main]

libfuzzer_sys::fuzz_target!(|data: &[u8]| crossroom_fuzz::onnx::run(data));

//! Put the shipped int8 LSTM and its golden set where the program includes them: the blob
//! as it is, the golden inputs and the host's int8 outputs as raw little-endian f32 (the
//! program has no safetensors reader; the host's is the real one).

use std::path::PathBuf;

fn main() {
    let out = PathBuf::from(std::env::var_os("OUT_DIR").expect("OUT_DIR"));
    let here = PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").expect("CARGO_MANIFEST_DIR"));
    let models = here.join("../../models");
    let blob = models.join("policy_lstm.q8");
    let golden = models.join("testdata/policy_lstm.golden.safetensors");
    for p in [&blob, &golden, &here.join("memory.x")] {
        println!("cargo:rerun-if-changed={}", p.display());
    }
    std::fs::copy(&blob, out.join("policy.q8")).unwrap_or_else(|e| panic!("{}: {e}", blob.display()));
    let bytes = std::fs::read(&golden).unwrap_or_else(|e| panic!("{}: {e}", golden.display()));
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("the golden set parses");
    for (name, file) in [("features", "features.f32"), ("int8", "int8.f32")] {
        let t = st.tensor(name).unwrap_or_else(|e| panic!("golden tensor {name}: {e}"));
        assert_eq!(t.dtype(), safetensors::Dtype::F32, "golden tensor {name}");
        std::fs::write(out.join(file), t.data()).expect("write");
    }
    // cortex-m-rt's link.x includes memory.x from the linker's search path.
    std::fs::copy(here.join("memory.x"), out.join("memory.x")).expect("memory.x");
    println!("cargo:rustc-link-search={}", out.display());
}

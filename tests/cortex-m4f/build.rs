//! Put the shipped int8 LSTM and its golden set where the program includes them: the blob
//! as it is, the golden inputs in the form the policy takes them on the vehicle (RGB8 camera
//! bytes for an end-to-end policy, little-endian f32 backbone features for a feature
//! policy) and the host's int8 outputs as raw little-endian f32 (the program has no
//! safetensors reader; the host's is the real one).

use std::path::PathBuf;

use crossroom_firmware::policy::Policy;
use crossroom_firmware::policy::float::FloatEncoder;

fn main() {
    let out = PathBuf::from(std::env::var_os("OUT_DIR").expect("OUT_DIR"));
    let here = PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").expect("CARGO_MANIFEST_DIR"));
    let models = here.join("../../models");
    let blob = models.join("policy_lstm.q8");
    let golden = models.join("testdata/policy_lstm.golden.safetensors");
    for p in [&blob, &golden, &here.join("memory.x")] {
        println!("cargo:rerun-if-changed={}", p.display());
    }
    let blob_bytes = std::fs::read(&blob).unwrap_or_else(|e| panic!("{}: {e}", blob.display()));
    let image = Policy::load(&blob_bytes).unwrap_or_else(|e| panic!("{}: {e}", blob.display())).image_size();
    std::fs::write(out.join("policy.q8"), &blob_bytes).expect("write the blob");
    let bytes = std::fs::read(&golden).unwrap_or_else(|e| panic!("{}: {e}", golden.display()));
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("the golden set parses");
    for (name, file) in [("features", "input.bin"), ("int8", "int8.f32")] {
        let t = st.tensor(name).unwrap_or_else(|e| panic!("golden tensor {name}: {e}"));
        assert_eq!(t.dtype(), safetensors::Dtype::F32, "golden tensor {name}");
        let data = match (name, image) {
            // The golden images are the encoder's [3][h][w] input in [0, 1]; the camera gives
            // the firmware RGB8, the bytes the host's replay quantised them back to.
            ("features", Some((w, h))) => {
                assert_eq!(t.shape().get(1), Some(&(3 * w * h)), "golden images of {w}x{h}: shape {:?}", t.shape());
                let frame = 4 * 3 * w * h;
                let f32s = |b: &[u8]| b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
                let frames: Vec<Vec<f32>> = t.data().chunks_exact(frame).map(f32s).collect();
                frames.iter().flat_map(|x| FloatEncoder::image_bytes(x, w, h)).collect()
            }
            _ => t.data().to_vec(),
        };
        std::fs::write(out.join(file), data).expect("write");
    }
    // cortex-m-rt's link.x includes memory.x from the linker's search path.
    std::fs::copy(here.join("memory.x"), out.join("memory.x")).expect("memory.x");
    println!("cargo:rustc-link-search={}", out.display());
}

//! Where a training run computes: burn's flex CPU backend (the default, every core) or its
//! wgpu backend on a GPU (Vulkan, Metal or DX12; lavapipe counts, slowly).
//!
//! Both are one [`Device`] to the trainer, which is written once for burn's dispatch
//! backend: the choice is a value, not a type parameter.

use std::fmt;
use std::sync::OnceLock;

use burn::tensor::wgpu::WgpuInitError;
use burn::tensor::{Device, DeviceKind};

use crate::TrainError;

/// A training backend, as `crossroom train --backend` names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ComputeBackend {
    /// burn-flex on the CPU (rayon over every core, SIMD kernels).
    #[default]
    Flex,
    /// burn's wgpu (cubecl) backend on the machine's preferred adapter: a discrete GPU
    /// before an integrated one, a software rasteriser (lavapipe) last.
    Wgpu,
}

impl ComputeBackend {
    /// Every backend, for help texts.
    pub const ALL: [ComputeBackend; 2] = [ComputeBackend::Flex, ComputeBackend::Wgpu];

    /// The device to train on, or why there is none.
    ///
    /// The wgpu runtime can be set up once per process; the first call does it and later
    /// calls (DAgger's fine-tuning, tests) get the same device or the same error.
    pub fn device(self) -> Result<Device, TrainError> {
        match self {
            ComputeBackend::Flex => Ok(Device::flex()),
            ComputeBackend::Wgpu => {
                static WGPU: OnceLock<Result<Device, String>> = OnceLock::new();
                WGPU.get_or_init(|| match Device::wgpu_options().init() {
                    Ok(device) => Ok(device),
                    // burn set the default runtime up already (an earlier tensor on the
                    // default device in this process), so an adapter exists: use it.
                    Err(WgpuInitError::Registration { .. }) => Ok(Device::wgpu(DeviceKind::DefaultDevice)),
                    Err(e) => Err(e.to_string()),
                })
                .clone()
                .map_err(|e| {
                    TrainError::Config(format!(
                        "--backend wgpu: no usable GPU adapter ({e}); install a Vulkan driver \
                             (mesa-vulkan-drivers gives lavapipe on any machine) or train with --backend flex"
                    ))
                })
            }
        }
    }
}

impl fmt::Display for ComputeBackend {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ComputeBackend::Flex => "flex",
            ComputeBackend::Wgpu => "wgpu",
        })
    }
}

impl std::str::FromStr for ComputeBackend {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        ComputeBackend::ALL
            .into_iter()
            .find(|b| b.to_string() == s)
            .ok_or_else(|| format!("unknown backend `{s}` (expected flex or wgpu)"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backends_parse_by_name_and_refuse_others() {
        for b in ComputeBackend::ALL {
            assert_eq!(b.to_string().parse::<ComputeBackend>(), Ok(b));
        }
        let e = "cuda".parse::<ComputeBackend>().expect_err("not a backend");
        assert!(e.contains("cuda") && e.contains("flex or wgpu"), "{e}");
    }
}

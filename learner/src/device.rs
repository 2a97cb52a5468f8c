//! Choosing where the learner computes.

use std::str::FromStr;

use tch::Device;

/// `--device cpu|cuda|auto`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    /// The CPU.
    Cpu,
    /// The first CUDA device (an error if there is none).
    Cuda,
    /// CUDA if available, else the CPU.
    #[default]
    Auto,
}

impl FromStr for DeviceChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" | "gpu" => Ok(Self::Cuda),
            "auto" => Ok(Self::Auto),
            _ => Err(format!("`{s}`: expected cpu, cuda or auto")),
        }
    }
}

impl std::fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Cpu => "cpu",
            Self::Cuda => "cuda",
            Self::Auto => "auto",
        })
    }
}

impl DeviceChoice {
    /// The tch device, or why it cannot be had.
    pub fn resolve(self) -> Result<Device, String> {
        match self {
            Self::Cpu => Ok(Device::Cpu),
            Self::Auto => Ok(Device::cuda_if_available()),
            Self::Cuda if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
            Self::Cuda => Err("--device cuda: no CUDA device is available to libtorch".into()),
        }
    }
}

/// One line describing libtorch's view of the hardware.
pub fn describe() -> String {
    format!(
        "libtorch: cuda available {}, {} cuda device(s), cudnn {}, {} CPU threads",
        tch::Cuda::is_available(),
        tch::Cuda::device_count(),
        tch::Cuda::cudnn_is_available(),
        tch::get_num_threads()
    )
}

/// The learner's default libtorch threads: the CPUs this process may run on, counting its
/// cgroup CPU quota and affinity mask (`std::thread::available_parallelism`). libtorch's own
/// default counts every core of the host, so a learner given one CPU in a container on a
/// many-core node would run that many spinning OpenMP threads (docs/deploy.md#co-tenancy).
pub fn default_threads() -> i32 {
    std::thread::available_parallelism().map_or(1, |n| n.get().min(1024) as i32)
}

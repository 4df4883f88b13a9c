//! Which device a process computes on, said out loud at start.
//!
//! libtorch falls back to the CPU without a word when its CUDA library is not in the process: rustc
//! links with `--as-needed`, which drops `libtorch_cuda` unless the build sets `OMT_CUDA=1`
//! (`common/build.rs`). So every process logs the device it uses, and a process that could compute on
//! a GPU warns when the machine has NVIDIA GPUs that libtorch cannot use, with the fix.

use std::fmt;
use std::path::Path;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use tch::Device;

/// Where a process computes: `learner.device` in the config, `--device` of `omt-learner eval` and
/// `omt-sim build`, and the scene encoder's device. Written `"auto"`, `"cpu"` or `"cuda"`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// CUDA when libtorch sees a device, else the CPU.
    #[default]
    Auto,
    /// The CPU.
    Cpu,
    /// The first CUDA device; an error naming the fix when there is none.
    Cuda,
}

impl DeviceChoice {
    /// The libtorch device this choice means on this machine.
    pub fn resolve(self) -> Result<Device, DeviceError> {
        resolve_with(self, &CudaStatus::probe())
    }

    /// The choice as written in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            DeviceChoice::Auto => "auto",
            DeviceChoice::Cpu => "cpu",
            DeviceChoice::Cuda => "cuda",
        }
    }
}

impl fmt::Display for DeviceChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for DeviceChoice {
    type Err = DeviceError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "auto" => Ok(DeviceChoice::Auto),
            "cpu" => Ok(DeviceChoice::Cpu),
            "cuda" => Ok(DeviceChoice::Cuda),
            other => Err(DeviceError::Unknown(other.to_owned())),
        }
    }
}

/// A device name that cannot be used here.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// Not one of the names.
    #[error("unknown device {0:?}: use \"auto\", \"cpu\" or \"cuda\"")]
    Unknown(String),
    /// `cuda` asked for, but libtorch sees no CUDA device.
    #[error("device \"cuda\" was asked for, but {why} (fix: {fix}, or use \"auto\" or \"cpu\")")]
    NoCuda {
        /// What is missing.
        why: String,
        /// How to get it.
        fix: String,
    },
}

/// What this machine and this process offer for CUDA.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CudaStatus {
    /// NVIDIA GPUs the kernel driver lists (`/proc/driver/nvidia/gpus`, else `/dev/nvidia<N>`).
    pub gpus: usize,
    /// Whether `libtorch_cuda` is loaded in this process (`/proc/self/maps`).
    pub linked: bool,
    /// CUDA devices libtorch sees.
    pub devices: usize,
}

impl CudaStatus {
    /// Looks at this machine and this process.
    pub fn probe() -> CudaStatus {
        let maps = std::fs::read_to_string("/proc/self/maps").unwrap_or_default();
        CudaStatus {
            gpus: count_gpus(Path::new("/proc/driver/nvidia/gpus"), Path::new("/dev")),
            linked: maps_hold_libtorch_cuda(&maps),
            devices: usize::try_from(tch::Cuda::device_count()).unwrap_or(0),
        }
    }

    /// Why libtorch cannot use this machine's GPUs and how to fix it; `None` when it can, or when
    /// there are none.
    pub fn problem(&self) -> Option<(String, String)> {
        if self.gpus == 0 || self.devices > 0 {
            return None;
        }
        let gpus =
            if self.gpus == 1 { "1 NVIDIA GPU".to_owned() } else { format!("{} NVIDIA GPUs", self.gpus) };
        Some(if self.linked {
            (
                format!("this machine has {gpus}, and libtorch_cuda is linked, but libtorch sees no CUDA device"),
                "check the driver with nvidia-smi, and that the venv's torch wheel is a CUDA build the driver supports"
                    .to_owned(),
            )
        } else {
            (
                format!("this machine has {gpus}, but this binary does not link libtorch's CUDA library (libtorch_cuda)"),
                "rebuild with `OMT_CUDA=1 cargo build --release` (docs/install.md, \"GPU builds\")".to_owned(),
            )
        })
    }

    /// One line for the start-up log.
    pub fn describe(&self) -> String {
        let gpus = match self.gpus {
            0 => "no NVIDIA GPU found".to_owned(),
            1 => "1 NVIDIA GPU".to_owned(),
            n => format!("{n} NVIDIA GPUs"),
        };
        let linked = if self.linked { "libtorch_cuda linked" } else { "libtorch_cuda not linked" };
        format!("{gpus}, {linked}, {} CUDA device(s) seen by libtorch", self.devices)
    }
}

fn resolve_with(choice: DeviceChoice, status: &CudaStatus) -> Result<Device, DeviceError> {
    match choice {
        DeviceChoice::Cpu => Ok(Device::Cpu),
        DeviceChoice::Auto | DeviceChoice::Cuda if status.devices > 0 => Ok(Device::Cuda(0)),
        DeviceChoice::Auto => Ok(Device::Cpu),
        DeviceChoice::Cuda => Err(match status.problem() {
            Some((why, fix)) => DeviceError::NoCuda { why, fix },
            None => DeviceError::NoCuda {
                why: "libtorch sees no CUDA device and the machine lists no NVIDIA GPU".to_owned(),
                fix: "run on a machine with an NVIDIA GPU and a CUDA build (docs/install.md, \"GPU builds\")"
                    .to_owned(),
            },
        }),
    }
}

/// A device in the words the logs use: `cpu`, `cuda:0`.
pub fn name(device: Device) -> String {
    match device {
        Device::Cpu => "cpu".to_owned(),
        Device::Cuda(i) => format!("cuda:{i}"),
        other => format!("{other:?}").to_lowercase(),
    }
}

/// Logs the device `process` computes on (info) and, when `gpu_capable` (the process would use a GPU
/// if libtorch had one) and the machine's GPUs are out of libtorch's reach, a warning with the fix.
/// Returns the lines it logged, warning last.
pub fn log_device(process: &str, device: Device, gpu_capable: bool) -> Vec<String> {
    let status = CudaStatus::probe();
    let mut lines = vec![format!("{process}: device {} ({})", name(device), status.describe())];
    tracing::info!("{}", lines[0]);
    if let (true, Device::Cpu, Some((why, fix))) = (gpu_capable, device, status.problem()) {
        let warning = format!("{process} computes on the CPU: {why} (fix: {fix})");
        tracing::warn!("{warning}");
        lines.push(warning);
    }
    lines
}

/// NVIDIA GPUs the driver lists: the entries of `proc_gpus` (one folder per GPU), or else the
/// `nvidia<N>` device files in `dev`.
fn count_gpus(proc_gpus: &Path, dev: &Path) -> usize {
    if let Ok(entries) = std::fs::read_dir(proc_gpus) {
        let n = entries.filter_map(|e| e.ok()).count();
        if n > 0 {
            return n;
        }
    }
    std::fs::read_dir(dev)
        .map(|entries| {
            entries
                .filter_map(|e| e.ok())
                .filter(|e| {
                    let name = e.file_name();
                    let name = name.to_string_lossy();
                    name.strip_prefix("nvidia")
                        .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
                })
                .count()
        })
        .unwrap_or(0)
}

/// Whether a `/proc/<pid>/maps` text maps `libtorch_cuda`.
fn maps_hold_libtorch_cuda(maps: &str) -> bool {
    maps.lines().any(|l| l.rsplit('/').next().is_some_and(|f| f.starts_with("libtorch_cuda")))
}

#[cfg(test)]
mod tests {
    use super::*;

    const NONE: CudaStatus = CudaStatus { gpus: 0, linked: false, devices: 0 };

    #[test]
    fn gpus_that_libtorch_cannot_use_are_named_with_the_fix() {
        assert_eq!(NONE.problem(), None, "no GPU, nothing to say");
        let unlinked = CudaStatus { gpus: 2, ..NONE };
        let (why, fix) = unlinked.problem().unwrap();
        assert!(why.contains("2 NVIDIA GPUs") && why.contains("does not link"), "{why}");
        assert!(fix.contains("OMT_CUDA=1"), "{fix}");
        let (why, fix) = CudaStatus { gpus: 1, linked: true, devices: 0 }.problem().unwrap();
        assert!(why.contains("1 NVIDIA GPU,") && why.contains("sees no CUDA device"), "{why}");
        assert!(fix.contains("nvidia-smi"), "{fix}");
        assert_eq!(CudaStatus { gpus: 1, linked: true, devices: 1 }.problem(), None, "usable");
    }

    #[test]
    fn names_resolve_to_what_the_machine_offers() {
        let gpu = CudaStatus { gpus: 1, linked: true, devices: 1 };
        let at = |name: &str, status: &CudaStatus| resolve_with(name.parse()?, status);
        assert_eq!(at("cpu", &gpu).unwrap(), Device::Cpu);
        assert_eq!(at("auto", &gpu).unwrap(), Device::Cuda(0));
        assert_eq!(at("cuda", &gpu).unwrap(), Device::Cuda(0));
        assert_eq!(at("auto", &NONE).unwrap(), Device::Cpu);
        let e = at("cuda", &CudaStatus { gpus: 1, ..NONE }).unwrap_err().to_string();
        assert!(e.contains("\"cuda\"") && e.contains("OMT_CUDA=1") && e.contains("\"cpu\""), "{e}");
        let e = at("cuda", &NONE).unwrap_err().to_string();
        assert!(e.contains("no NVIDIA GPU"), "{e}");
        let e = at("gpu", &NONE).unwrap_err().to_string();
        assert!(e.contains("\"gpu\"") && e.contains("\"auto\""), "{e}");
        for c in [DeviceChoice::Auto, DeviceChoice::Cpu, DeviceChoice::Cuda] {
            assert_eq!(c.to_string().parse::<DeviceChoice>().unwrap(), c);
            assert_eq!(serde_json::to_string(&c).unwrap(), format!("\"{c}\""), "the config's spelling");
        }
    }

    #[test]
    fn gpus_are_counted_from_the_driver_or_the_device_files() {
        let dir = tempfile::tempdir().unwrap();
        let (proc_gpus, dev) = (dir.path().join("gpus"), dir.path().join("dev"));
        std::fs::create_dir_all(&dev).unwrap();
        assert_eq!(count_gpus(&proc_gpus, &dev), 0);
        for f in ["nvidia0", "nvidia1", "nvidiactl", "nvidia-uvm", "null"] {
            std::fs::write(dev.join(f), b"").unwrap();
        }
        assert_eq!(count_gpus(&proc_gpus, &dev), 2, "nvidia<N> only");
        std::fs::create_dir_all(proc_gpus.join("0000:01:00.0")).unwrap();
        assert_eq!(count_gpus(&proc_gpus, &dev), 1, "the driver's list wins");
    }

    #[test]
    fn libtorch_cuda_is_found_in_the_process_maps() {
        let cpu = "7f00-7f01 r-xp 00000000 08:01 1 /venv/torch/lib/libtorch_cpu.so\n";
        assert!(!maps_hold_libtorch_cuda(cpu));
        let gpu = format!("{cpu}7f02-7f03 r-xp 00000000 08:01 2 /venv/torch/lib/libtorch_cuda.so\n");
        assert!(maps_hold_libtorch_cuda(&gpu));
    }

    #[test]
    fn this_process_is_described_and_a_cpu_build_is_consistent() {
        let s = CudaStatus::probe();
        if !s.linked {
            assert_eq!(s.devices, 0, "no CUDA device without libtorch_cuda");
        }
        let lines = log_device("test", Device::Cpu, true);
        assert!(
            lines[0].starts_with("test: device cpu (") && lines[0].contains("libtorch_cuda"),
            "{lines:?}"
        );
        assert_eq!(lines.len() == 2, s.problem().is_some(), "a warning exactly when GPUs are out of reach");
        assert_eq!(log_device("actor 0", Device::Cpu, false).len(), 1, "no warning for a CPU-only role");
    }
}

//! `--device`: where the network runs (and trains).

use std::str::FromStr;

use candle_core::Device;

use crate::user_error;

/// A compute device named on the command line: `cpu`, `cuda` (GPU 0) or `cuda:N`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ComputeDevice {
    /// The CPU (every build).
    #[default]
    Cpu,
    /// CUDA GPU number N (a build with the `cuda` feature).
    Cuda(usize),
}

impl FromStr for ComputeDevice {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "cpu" => Ok(ComputeDevice::Cpu),
            "cuda" | "gpu" => Ok(ComputeDevice::Cuda(0)),
            other => match other.strip_prefix("cuda:").map(str::parse::<usize>) {
                Some(Ok(n)) => Ok(ComputeDevice::Cuda(n)),
                _ => Err(format!("{s:?}: expected cpu, cuda or cuda:N (N the GPU number)")),
            },
        }
    }
}

impl std::fmt::Display for ComputeDevice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ComputeDevice::Cpu => f.write_str("cpu"),
            ComputeDevice::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

/// Whether this binary was built with CUDA support (the `cuda` cargo feature).
pub const CUDA_BUILT: bool = cfg!(feature = "cuda");

impl ComputeDevice {
    /// Opens the device the network is about to run on; a CUDA device in a build without the
    /// `cuda` feature, or one that the driver cannot open, is a user error saying what to do.
    /// It also loads the BLAS `EVRECON_BLAS` names: opened here, so a run that needs no network
    /// (`reconstruct --geometry gt`, `--predictions`) reads neither `--device` nor the variable.
    pub fn open(self) -> anyhow::Result<Device> {
        let blas = evrecon_model::blas::init(&evrecon_model::blas::BlasChoice::from_env()).map_err(user_error)?;
        tracing::info!("f32 Linear layers through {}", blas.unwrap_or("gemm"));
        match self {
            ComputeDevice::Cpu => Ok(Device::Cpu),
            ComputeDevice::Cuda(_) if !CUDA_BUILT => Err(user_error(format!(
                "--device {self}: this evrecon was built without CUDA; build it with `cargo build --release -p evrecon --features cuda` (README, \"On a GPU\") or use --device cpu"
            ))),
            ComputeDevice::Cuda(n) => Device::new_cuda(n).map_err(|e| {
                user_error(format!(
                    "--device {self}: cannot open CUDA device {n}: {e} (is the NVIDIA driver loaded and the GPU visible? nvidia-smi lists them)"
                ))
            }),
        }
    }
}

/// `--dtype`: the number format of the network's Linear layers.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum DtypeChoice {
    /// bf16 where the CPU multiplies it natively (AMX), else f32.
    #[default]
    Auto,
    /// f32 throughout: parity with the reference implementation.
    F32,
    /// bf16 x bf16 -> f32 products in the transformer's Linear layers (PyTorch autocast's
    /// split: norms, softmax and residuals stay f32). Without AMX it runs, slower than f32.
    Bf16,
}

impl DtypeChoice {
    /// The precision to run with on `device`.
    pub fn resolve(self, device: ComputeDevice) -> anyhow::Result<evrecon_model::Precision> {
        use evrecon_model::Precision;
        match (self, device) {
            (DtypeChoice::F32, _) => Ok(Precision::F32),
            (DtypeChoice::Auto, ComputeDevice::Cpu) => Ok(Precision::best_for_this_cpu()),
            (DtypeChoice::Bf16, ComputeDevice::Cpu) => Ok(Precision::Bf16),
            (DtypeChoice::Auto, ComputeDevice::Cuda(_)) => Ok(Precision::F32),
            (DtypeChoice::Bf16, ComputeDevice::Cuda(_)) => Err(user_error(format!(
                "--dtype bf16 --device {device}: the bf16 kernels are the CPU's (AMX); on CUDA the network runs in f32 (use --dtype f32 or auto)"
            ))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_names_parse_and_print_back() {
        for (text, device) in [("cpu", ComputeDevice::Cpu), ("cuda", ComputeDevice::Cuda(0)), ("CUDA:3", ComputeDevice::Cuda(3))] {
            assert_eq!(text.parse::<ComputeDevice>().unwrap(), device);
        }
        assert_eq!(ComputeDevice::Cuda(2).to_string().parse::<ComputeDevice>().unwrap(), ComputeDevice::Cuda(2));
        for bad in ["metal", "cuda:", "cuda:x", "cuda:-1", ""] {
            let err = bad.parse::<ComputeDevice>().unwrap_err();
            assert!(err.contains("expected cpu, cuda or cuda:N"), "{bad:?}: {err}");
        }
    }

    #[test]
    fn cuda_in_a_cpu_build_is_a_clear_error() {
        if CUDA_BUILT {
            return;
        }
        let err = ComputeDevice::Cuda(0).open().unwrap_err().to_string();
        assert!(err.contains("built without CUDA") && err.contains("--features cuda"), "{err}");
        assert!(matches!(ComputeDevice::Cpu.open().unwrap(), Device::Cpu));
    }

    #[test]
    fn dtype_choices_resolve_per_device() {
        use evrecon_model::Precision;
        let cpu = ComputeDevice::Cpu;
        assert_eq!(DtypeChoice::F32.resolve(cpu).unwrap(), Precision::F32);
        assert_eq!(DtypeChoice::Bf16.resolve(cpu).unwrap(), Precision::Bf16);
        let auto = DtypeChoice::Auto.resolve(cpu).unwrap();
        assert_eq!(auto == Precision::Bf16, evrecon_model::bf16::amx_available(), "auto is bf16 exactly where the CPU has AMX");
        assert_eq!(DtypeChoice::Auto.resolve(ComputeDevice::Cuda(0)).unwrap(), Precision::F32);
        let err = DtypeChoice::Bf16.resolve(ComputeDevice::Cuda(0)).unwrap_err().to_string();
        assert!(err.contains("--dtype bf16") && err.contains("CPU"), "{err}");
    }
}

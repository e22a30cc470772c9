//! Where a run executes: the [`Backend`] a caller asks for and the
//! [`Device`] it resolves to. Below both the builder and the tracer.
//!
//! **One budget.** A device carries the run's GPU memory budget: the GPU
//! context owns it (every buffer is charged to it), and the CPU device
//! holds the same number, because blocks are sized for a GPU budget
//! wherever they are built (a file built on the CPU traces on a GPU of
//! that budget). [`Device::budget`] is the one place the builder reads it.

use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuOptions};

/// Where the stages run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Backend {
    /// The GPU when a hardware adapter exists; the CPU with a notice when
    /// the only adapter is a software one (device type `Cpu`, such as
    /// lavapipe: the CPU backend is faster on the same cores) or there is
    /// none (no adapter is an error instead when `MLBVH_REQUIRE_GPU=1`).
    #[default]
    Auto,
    /// The GPU; no adapter is an error.
    Gpu,
    /// The CPU twins.
    Cpu,
}

impl std::str::FromStr for Backend {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "auto" => Ok(Backend::Auto),
            "gpu" => Ok(Backend::Gpu),
            "cpu" => Ok(Backend::Cpu),
            _ => {
                Err(Error::InvalidOption { name: "backend", what: format!("{s:?} is not auto, gpu or cpu") })
            }
        }
    }
}

/// The device a run uses, resolved from a [`Backend`].
#[derive(Debug)]
pub enum Device {
    /// A GPU context; its [`Budget`](crate::gpu::Budget) is the run's budget.
    Gpu(Box<GpuContext>),
    /// The CPU twins. `budget` is the GPU budget in bytes that blocks are
    /// sized for (see the module doc); [`Device::cpu`] makes one.
    Cpu { budget: u64 },
}

impl Device {
    /// Resolves `backend`. With `Auto` and no adapter or only a software
    /// one, returns the CPU and a notice to show the user; without an
    /// adapter `MLBVH_REQUIRE_GPU=1` makes that an error.
    pub fn open(backend: Backend, options: GpuOptions) -> Result<(Device, Option<String>)> {
        let budget = options.budget_bytes;
        match backend {
            Backend::Cpu => Ok((Device::cpu(budget), None)),
            Backend::Gpu => Ok((Device::Gpu(Box::new(GpuContext::new(options)?)), None)),
            Backend::Auto => match GpuContext::new(options) {
                Ok(ctx) if ctx.is_software() => Ok((
                    Device::cpu(budget),
                    Some(format!(
                        "{} is a software adapter; running on the CPU backend, faster on the same \
                         cores (--backend gpu uses the adapter)",
                        ctx.adapter_name()
                    )),
                )),
                Ok(ctx) => Ok((Device::Gpu(Box::new(ctx)), None)),
                Err(e @ (Error::NoAdapter(_) | Error::Device(_))) => {
                    if require_gpu() {
                        return Err(e);
                    }
                    Ok((Device::cpu(budget), Some(format!("{e}; running on the CPU backend"))))
                }
                Err(e) => Err(e),
            },
        }
    }
    /// The CPU twins, with blocks sized for a GPU budget of `budget` bytes
    /// (checked against [`MIN_BUDGET_BYTES`](crate::MIN_BUDGET_BYTES) when
    /// a build starts, as a GPU context checks its own when created).
    pub const fn cpu(budget: u64) -> Device {
        Device::Cpu { budget }
    }
    /// The run's GPU budget in bytes: the GPU context's, or the one the CPU
    /// device was made with.
    pub fn budget(&self) -> u64 {
        match self {
            Device::Gpu(g) => g.budget().limit(),
            Device::Cpu { budget } => *budget,
        }
    }
    /// The GPU context, if this is the GPU.
    pub fn gpu(&self) -> Option<&GpuContext> {
        match self {
            Device::Gpu(g) => Some(g),
            Device::Cpu { .. } => None,
        }
    }
    pub fn name(&self) -> &'static str {
        match self {
            Device::Gpu(_) => "gpu",
            Device::Cpu { .. } => "cpu",
        }
    }
    pub fn adapter(&self) -> String {
        match self {
            Device::Gpu(g) => g.adapter_name().to_string(),
            Device::Cpu { .. } => "cpu".into(),
        }
    }
}

/// True when `MLBVH_REQUIRE_GPU=1`.
pub fn require_gpu() -> bool {
    std::env::var("MLBVH_REQUIRE_GPU").is_ok_and(|v| v == "1")
}

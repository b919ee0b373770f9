//! Numeric precision of the network (`--precision fp32|bf16|auto`): mixed precision with
//! PyTorch's autocast policy. In bf16, convolutions and matrix products run in bfloat16 (on
//! AMX or AVX512-BF16 through oneDNN, or on CUDA), while the master weights, Adam's moments,
//! batch-norm statistics and the three losses stay in fp32. This is a training speed lever
//! (about 3x per step on a CPU with AMX), not a change to the paper's method.
//!
//! libtorch's own autocast does the casting, through a small C++ shim (`cpp/extras.cpp`):
//! tch binds autocast for CUDA and fp16 only.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use tch::Device;

/// The precision the network computes in.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    Fp32,
    /// Autocast to bfloat16, with fp32 master weights.
    Bf16,
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Precision::Fp32 => "fp32",
            Precision::Bf16 => "bf16",
        })
    }
}

/// What the user asked for: a precision, or `auto` (bf16 where the hardware runs it fast).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum PrecisionChoice {
    #[default]
    Auto,
    Fixed(Precision),
}

impl std::str::FromStr for PrecisionChoice {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<PrecisionChoice> {
        match s {
            "auto" => Ok(PrecisionChoice::Auto),
            "fp32" => Ok(PrecisionChoice::Fixed(Precision::Fp32)),
            "bf16" => Ok(PrecisionChoice::Fixed(Precision::Bf16)),
            other => bail!("--precision '{other}': expected fp32, bf16 or auto"),
        }
    }
}

/// Whether the CPU has native bfloat16 arithmetic (AMX-BF16 or AVX512-BF16), from
/// /proc/cpuinfo. `DPVL_NO_BF16=1` in the environment reports no support, to check the fp32
/// path on a machine that has it.
pub fn cpu_has_bf16() -> bool {
    if std::env::var_os("DPVL_NO_BF16").is_some_and(|v| !v.is_empty() && v != "0") {
        return false;
    }
    std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|text| cpuinfo_has_bf16(&text))
}

/// Whether a /proc/cpuinfo text lists `amx_bf16` or `avx512_bf16` among its flags.
pub fn cpuinfo_has_bf16(cpuinfo: &str) -> bool {
    cpuinfo
        .lines()
        .filter(|l| l.starts_with("flags"))
        .flat_map(|l| l.split_whitespace())
        .any(|f| f == "amx_bf16" || f == "avx512_bf16")
}

/// The precision to run in, and why, for the log. `cpu_bf16` is [`cpu_has_bf16`] (a
/// parameter, so that a test can turn the detection off).
pub fn resolve(choice: PrecisionChoice, device: Device, cpu_bf16: bool) -> (Precision, String) {
    let on_cuda = matches!(device, Device::Cuda(_));
    match choice {
        PrecisionChoice::Fixed(Precision::Bf16) if !on_cuda && !cpu_bf16 => (
            Precision::Bf16,
            "bf16 as asked, but this CPU has neither AMX-BF16 nor AVX512-BF16: it is emulated and slower than fp32"
                .into(),
        ),
        PrecisionChoice::Fixed(p) => (p, format!("{p} as asked")),
        PrecisionChoice::Auto if on_cuda => (Precision::Bf16, "auto: bf16 on CUDA".into()),
        PrecisionChoice::Auto if cpu_bf16 => (
            Precision::Bf16,
            "auto: bf16, the CPU has AMX-BF16 or AVX512-BF16".into(),
        ),
        PrecisionChoice::Auto => (
            Precision::Fp32,
            "auto: fp32, the CPU has no native bf16 (AMX-BF16, AVX512-BF16)".into(),
        ),
    }
}

extern "C" {
    fn dpvl_autocast_set_bf16(device: i32, enabled: bool) -> bool;
    fn dpvl_autocast_is_enabled(device: i32) -> bool;
    fn dpvl_autocast_dtype(device: i32) -> i32;
}

fn device_code(device: Device) -> i32 {
    match device {
        Device::Cuda(_) => 1,
        _ => 0,
    }
}

/// Autocast to bf16 on one device for this thread while it lives, as PyTorch's
/// `torch.autocast(device, torch.bfloat16)` block: on leaving the outermost one, the cache of
/// cast weights is cleared (they change at every optimiser step) and the previous state is
/// restored.
pub struct Autocast {
    device: i32,
    was_enabled: bool,
}

impl Autocast {
    pub fn bf16(device: Device) -> Autocast {
        let device = device_code(device);
        // SAFETY: the shim only sets thread-local flags of libtorch.
        let was_enabled = unsafe { dpvl_autocast_set_bf16(device, true) };
        torch_sys::autocast_increment_nesting();
        Autocast {
            device,
            was_enabled,
        }
    }
}

impl Drop for Autocast {
    fn drop(&mut self) {
        if torch_sys::autocast_decrement_nesting() == 0 {
            torch_sys::autocast_clear_cache();
        }
        // SAFETY: as in `bf16`.
        unsafe {
            dpvl_autocast_set_bf16(self.device, self.was_enabled);
        }
    }
}

/// Whether autocast is on for `device` in this thread, and whether it casts to bf16.
pub fn autocast_state(device: Device) -> (bool, bool) {
    let d = device_code(device);
    // SAFETY: reads thread-local flags. 15 is c10::ScalarType::BFloat16.
    unsafe { (dpvl_autocast_is_enabled(d), dpvl_autocast_dtype(d) == 15) }
}

/// The message a shim function left in its error buffer (NUL-terminated).
pub(crate) fn shim_error(buf: &[u8]) -> String {
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    String::from_utf8_lossy(&buf[..end]).into_owned()
}

mod torch_sys {
    //! The nesting counter and cast cache that tch's own autocast wrapper uses, exposed by
    //! torch-sys's C API.
    extern "C" {
        fn at_autocast_increment_nesting() -> i32;
        fn at_autocast_decrement_nesting() -> i32;
        fn at_autocast_clear_cache();
    }

    pub fn autocast_increment_nesting() -> i32 {
        // SAFETY: a counter in libtorch's thread-local state.
        unsafe { at_autocast_increment_nesting() }
    }

    pub fn autocast_decrement_nesting() -> i32 {
        // SAFETY: as above.
        unsafe { at_autocast_decrement_nesting() }
    }

    pub fn autocast_clear_cache() {
        // SAFETY: clears libtorch's thread-local cache of cast tensors.
        unsafe { at_autocast_clear_cache() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Kind, Tensor};

    #[test]
    fn auto_picks_bf16_only_where_it_is_native() {
        let cpu = Device::Cpu;
        assert_eq!(resolve(PrecisionChoice::Auto, cpu, true).0, Precision::Bf16);
        assert_eq!(
            resolve(PrecisionChoice::Auto, cpu, false).0,
            Precision::Fp32
        );
        assert_eq!(
            resolve(PrecisionChoice::Auto, Device::Cuda(0), false).0,
            Precision::Bf16
        );
        let fp32 = PrecisionChoice::Fixed(Precision::Fp32);
        assert_eq!(resolve(fp32, cpu, true).0, Precision::Fp32);
        // bf16 asked for without hardware support runs, with a word on why it is slow.
        let (p, why) = resolve(PrecisionChoice::Fixed(Precision::Bf16), cpu, false);
        assert_eq!(p, Precision::Bf16);
        assert!(why.contains("emulated"), "{why}");
        assert!("fp16".parse::<PrecisionChoice>().is_err());
        assert_eq!(
            "auto".parse::<PrecisionChoice>().unwrap(),
            PrecisionChoice::Auto
        );
    }

    #[test]
    fn cpuinfo_flags_are_read_as_words() {
        let with = "processor\t: 0\nflags\t\t: fpu sse avx512f avx512_bf16 amx_tile\n";
        let without =
            "processor\t: 0\nflags\t\t: fpu sse avx512f amx_tile\nmodel name: avx512_bf16 fake\n";
        assert!(cpuinfo_has_bf16(with));
        assert!(!cpuinfo_has_bf16(without));
    }

    #[test]
    fn autocast_runs_convolutions_in_bf16_and_restores_the_state() {
        let x = Tensor::rand([1, 3, 8, 8], (Kind::Float, Device::Cpu));
        let w = Tensor::rand([4, 3, 3, 3], (Kind::Float, Device::Cpu));
        assert!(!autocast_state(Device::Cpu).0);
        let y = {
            let _a = Autocast::bf16(Device::Cpu);
            assert_eq!(autocast_state(Device::Cpu), (true, true));
            {
                // Nested blocks keep it on.
                let _b = Autocast::bf16(Device::Cpu);
            }
            assert!(autocast_state(Device::Cpu).0);
            x.conv2d(&w, None::<Tensor>, [1, 1], [1, 1], [1, 1], 1)
        };
        assert_eq!(y.kind(), Kind::BFloat16);
        assert!(!autocast_state(Device::Cpu).0);
        let z = x.conv2d(&w, None::<Tensor>, [1, 1], [1, 1], [1, 1], 1);
        assert_eq!(z.kind(), Kind::Float);
        // The bf16 result is the fp32 one to bf16's 8 bits of mantissa.
        let rel = ((y.to_kind(Kind::Float) - &z).abs().max() / z.abs().max()).double_value(&[]);
        assert!(rel < 2e-2, "{rel}");
    }
}

//! The vector instruction set our own kernels run on (the SiLU, the SRG pair loop, the Winograd
//! transforms, the slicer's gather): the widest this CPU has, detected at run time so that one
//! binary runs everywhere, and capped by `USVIEW_MAX_SIMD=avx2|portable` where asked. The cap
//! lets an AVX-512 machine time what an AVX2-only CPU runs, beside oneDNN's
//! `ONEDNN_MAX_CPU_ISA=AVX2` (docs/benchmarks.md, "AVX2 stand-in"); tests call every path
//! directly whatever the level.
use std::sync::OnceLock;

/// Instruction sets, narrowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Simd {
    /// Plain Rust, whatever the compiler's baseline target gives.
    Portable,
    /// AVX2 with FMA (every x86 CPU with AVX2 this project has met has FMA too).
    Avx2,
    /// AVX-512 Foundation (with FMA).
    Avx512,
}

impl Simd {
    /// `portable`, `avx2` or `avx512`, as `bench` and the model descriptions print it.
    pub fn name(self) -> &'static str {
        match self {
            Simd::Portable => "portable",
            Simd::Avx2 => "avx2",
            Simd::Avx512 => "avx512",
        }
    }

    /// The level `USVIEW_MAX_SIMD` names (case-insensitive), if it names one.
    pub fn parse(s: &str) -> Option<Simd> {
        match s.trim().to_ascii_lowercase().as_str() {
            "portable" | "scalar" | "none" => Some(Simd::Portable),
            "avx2" => Some(Simd::Avx2),
            "avx512" | "avx-512" => Some(Simd::Avx512),
            _ => None,
        }
    }
}

/// The widest level this CPU runs.
pub fn detected() -> Simd {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("fma") {
            return Simd::Avx512;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            return Simd::Avx2;
        }
    }
    Simd::Portable
}

/// The level our kernels run at: [`detected`], lowered to `USVIEW_MAX_SIMD` when that is set
/// (a cap never raises it). A value that names no level is reported once on stderr and ignored.
/// Read once per process. Every level it returns is one the CPU runs, which is what the
/// dispatching `unsafe` calls rely on.
pub fn level() -> Simd {
    static LEVEL: OnceLock<Simd> = OnceLock::new();
    *LEVEL.get_or_init(|| capped(detected(), std::env::var("USVIEW_MAX_SIMD").ok().as_deref()))
}

fn capped(found: Simd, cap: Option<&str>) -> Simd {
    match cap.map(|c| (c, Simd::parse(c))) {
        None => found,
        Some((_, Some(cap))) => found.min(cap),
        Some((raw, None)) => {
            eprintln!("usview: USVIEW_MAX_SIMD={raw:?} names no level (avx512, avx2, portable): ignored");
            found
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cap_lowers_and_never_raises() {
        assert_eq!(capped(Simd::Avx512, Some("avx2")), Simd::Avx2);
        assert_eq!(capped(Simd::Avx512, Some("AVX2 ")), Simd::Avx2);
        assert_eq!(capped(Simd::Avx2, Some("avx512")), Simd::Avx2);
        assert_eq!(capped(Simd::Avx2, Some("portable")), Simd::Portable);
        assert_eq!(capped(Simd::Avx512, None), Simd::Avx512);
        assert_eq!(
            capped(Simd::Avx2, Some("sse9")),
            Simd::Avx2,
            "an unknown value is ignored"
        );
        assert!(level() <= detected());
        assert_eq!(Simd::parse(Simd::Avx2.name()), Some(Simd::Avx2));
    }
}

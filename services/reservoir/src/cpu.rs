//! Which SIMD instructions the kernels may use: what this CPU has, read once, capped by
//! `ECHOLOC_SIMD` if it is set.
//!
//! The levels are ordered; each kernel runs the best implementation it has at or below the
//! level in force (see [`Simd::in_force`]):
//!
//! | kernel                          | `avx512-vnni`  | `avx512`        | `avx2`        | `portable` |
//! |---------------------------------|----------------|-----------------|---------------|------------|
//! | int8 dense W_res ([`crate::int8`])  | `VPDPBUSD`     | AVX2            | `VPMADDWD`    | integers   |
//! | int8 sparse W_res               | `VPDPWSSD`     | `VPMADDWD` ×32  | gathers       | integers   |
//! | f32 dense row ([`crate::kernel`]) | AVX2           | AVX2            | FMA ×8        | `mul_add`  |
//! | f32 sparse row                  | 16-lane gather | 16-lane gather  | 8-lane gather | `mul_add`  |
//! | readout, 4 classes a pass       | AVX-512        | AVX-512         | 2 classes     | 2 classes  |
//!
//! Every implementation of a kernel gives the same bits (the tests compare each one with the
//! portable path), so the level changes speed, never a prediction. `ECHOLOC_SIMD=avx2` (or
//! `portable`, …) forces a lower level: that is how the suite runs the paths a CPU without
//! AVX-512 would take, on one that has it. A level above what the CPU has is capped to what it
//! has (it cannot be run); an unknown value is refused by [`check_env`], which every binary that
//! runs a reservoir calls at start.

use std::sync::OnceLock;

/// The environment variable that caps the level.
pub const ENV: &str = "ECHOLOC_SIMD";

/// A SIMD level, lowest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Simd {
    /// Plain Rust.
    Portable,
    /// AVX2 and FMA.
    Avx2,
    /// AVX-512 F, BW and DQ (with AVX2 and FMA): Skylake-SP and later, Zen 4.
    Avx512,
    /// AVX-512 VNNI too: Cascade Lake, Ice Lake and later, Zen 4.
    Avx512Vnni,
}

impl Simd {
    /// Every level, lowest first.
    pub const ALL: [Simd; 4] = [Simd::Portable, Simd::Avx2, Simd::Avx512, Simd::Avx512Vnni];

    /// The level's name, as `ECHOLOC_SIMD` takes it.
    pub fn name(self) -> &'static str {
        match self {
            Simd::Portable => "portable",
            Simd::Avx2 => "avx2",
            Simd::Avx512 => "avx512",
            Simd::Avx512Vnni => "avx512-vnni",
        }
    }

    /// The level named `s` (as [`Simd::name`] writes it).
    pub fn parse(s: &str) -> Result<Simd, String> {
        Simd::ALL
            .into_iter()
            .find(|l| l.name() == s.trim())
            .ok_or_else(|| {
                let names: Vec<&str> = Simd::ALL.iter().map(|l| l.name()).collect();
                format!("{ENV}={s:?}: expected one of {}", names.join(", "))
            })
    }

    /// The highest level this CPU has.
    pub fn supported() -> Simd {
        static LEVEL: OnceLock<Simd> = OnceLock::new();
        *LEVEL.get_or_init(probe)
    }

    /// The level the kernels run at: [`Simd::supported`], capped by `ECHOLOC_SIMD`.
    pub fn in_force() -> Simd {
        static LEVEL: OnceLock<Simd> = OnceLock::new();
        *LEVEL.get_or_init(|| match cap() {
            Some(Ok(cap)) => cap.min(Simd::supported()),
            _ => Simd::supported(),
        })
    }

    /// Whether a kernel may run at this level here (the CPU has it and it is not above the
    /// cap). The tests that compare paths run every available one.
    pub fn available(self) -> bool {
        self <= Simd::in_force()
    }

    /// The available levels, lowest first.
    pub fn each_available() -> impl Iterator<Item = Simd> {
        Simd::ALL.into_iter().filter(|l| l.available())
    }
}

impl std::fmt::Display for Simd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

fn cap() -> Option<Result<Simd, String>> {
    let v = std::env::var_os(ENV).filter(|v| !v.is_empty())?;
    Some(match v.to_str() {
        Some(s) => Simd::parse(s),
        None => Err(format!("{ENV}: not UTF-8")),
    })
}

/// Refuses an `ECHOLOC_SIMD` that names no level (the kernels would otherwise ignore it).
pub fn check_env() -> Result<(), String> {
    match cap() {
        Some(Err(e)) => Err(e),
        _ => Ok(()),
    }
}

/// One line for logs and reports: the level in force, what the CPU has, and the cap.
pub fn describe() -> String {
    let (have, used) = (Simd::supported(), Simd::in_force());
    match std::env::var(ENV).ok().filter(|v| !v.is_empty()) {
        Some(v) => format!("SIMD {used} (CPU has {have}; {ENV}={v})"),
        None => format!("SIMD {used} (what the CPU has)"),
    }
}

#[cfg(target_arch = "x86_64")]
fn probe() -> Simd {
    let f = |name: &str| match name {
        "avx2" => is_x86_feature_detected!("avx2"),
        "fma" => is_x86_feature_detected!("fma"),
        "avx512f" => is_x86_feature_detected!("avx512f"),
        "avx512bw" => is_x86_feature_detected!("avx512bw"),
        "avx512dq" => is_x86_feature_detected!("avx512dq"),
        "avx512vnni" => is_x86_feature_detected!("avx512vnni"),
        _ => unreachable!("not probed: {name}"),
    };
    if !(f("avx2") && f("fma")) {
        Simd::Portable
    } else if !(f("avx512f") && f("avx512bw") && f("avx512dq")) {
        Simd::Avx2
    } else if !f("avx512vnni") {
        Simd::Avx512
    } else {
        Simd::Avx512Vnni
    }
}

#[cfg(not(target_arch = "x86_64"))]
fn probe() -> Simd {
    Simd::Portable
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levels_parse_by_name_and_an_unknown_one_is_refused_naming_the_choices() {
        for l in Simd::ALL {
            assert_eq!(Simd::parse(l.name()), Ok(l));
        }
        let e = Simd::parse("avx1024").unwrap_err();
        assert!(
            e.contains("ECHOLOC_SIMD=\"avx1024\"") && e.contains("avx2"),
            "{e}"
        );
    }

    #[test]
    fn the_level_in_force_is_never_above_what_the_cpu_has_nor_the_cap() {
        // A typo in the suite's ECHOLOC_SIMD must fail it, not run the default paths.
        check_env().unwrap();
        assert!(Simd::in_force() <= Simd::supported());
        assert!(Simd::Portable.available());
        if let Some(Ok(cap)) = cap() {
            assert!(Simd::in_force() <= cap);
        }
        // The suite's record of which paths the kernel comparisons ran (shown with --nocapture).
        let ran: Vec<&str> = Simd::each_available().map(Simd::name).collect();
        println!("{}: kernel comparisons run {}", describe(), ran.join(", "));
    }
}

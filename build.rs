//! Links the `volgrasp` binary as a position-dependent executable on Linux.
//!
//! A position-independent one starts with ~40,000 relocations to apply, which dirty about
//! 150 pages before `main`: half a millisecond, a fifth of a no-op rerun (docs/PERFORMANCE.md,
//! "No-op rerun"). The price is that the binary itself loads at a fixed address (its
//! libraries, stack and heap are still randomized), as Go binaries do by default.
fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    let linux = std::env::var("CARGO_CFG_TARGET_OS").is_ok_and(|os| os == "linux");
    let gnu_or_musl =
        std::env::var("CARGO_CFG_TARGET_ENV").is_ok_and(|env| env == "gnu" || env == "musl");
    if linux && gnu_or_musl {
        println!("cargo:rustc-link-arg-bins=-no-pie");
    }
}

//! Memory up front: what a run, a batch of environments or a benchmark would allocate, checked
//! against what the machine has before anything is allocated, so `--envs 5000000` is an error
//! that gives the figure at once instead of a machine that swaps until it gives out.
//!
//! The figures are estimates of the large allocations (each named after the field that sizes
//! it), not of every byte: a check refuses what cannot fit, it does not promise what can.

use anyhow::{bail, Result};

use crate::render::FRAME_LEN;

/// Resident bytes of one environment: its rapier world (bodies, colliders, multibody, broad
/// phase, contact graph), its scene handle, episode record and draw list. Measured with
/// `cargo run --release --example env_memory` (the RSS growth of 4,096 worlds after three steps,
/// divided): 79.4 KiB per world (2026-12-16, the system allocator); 128 KiB leaves room for
/// allocator slack and for contacts that later steps make.
pub const ENV_BYTES: u64 = 128 << 10;

/// Bytes per minibatch sample of one Eq. 5 update (the learner's activations and their
/// gradients: the encoder's three conv maps on s and s′, the decoder's 8192-unit layer and four
/// conv maps, each kept for the backward pass, plus the 3×3 patch matrices of the widest conv).
/// An estimate from the layer sizes (`agent::nets`), not a measurement: 4 MiB.
pub const LEARNER_BYTES_PER_SAMPLE: u64 = 4 << 20;

/// The large allocations of something about to be built: (what sizes it, bytes).
#[derive(Clone, Debug, Default)]
pub struct Need {
    parts: Vec<(String, u64)>,
}

impl Need {
    /// Adds `count` × `each` bytes, sized by `what` (a field or flag, named in errors).
    pub fn add(&mut self, what: impl Into<String>, count: u64, each: u64) -> &mut Self {
        self.parts.push((what.into(), count.saturating_mul(each)));
        self
    }

    /// The total, in bytes (saturating).
    pub fn total(&self) -> u64 {
        self.parts.iter().fold(0u64, |s, p| s.saturating_add(p.1))
    }

    /// Refuses a total over the memory this machine has available now (`MemAvailable` of
    /// /proc/meminfo; where that cannot be read, over 1 TiB), or over `LAGRASP_MEMORY_LIMIT`
    /// when that is set (bytes, or with a suffix K, M, G or T of 1024s: a cap for shared
    /// machines), naming the parts.
    pub fn check(&self) -> Result<()> {
        if let Ok(v) = std::env::var(LIMIT_VAR) {
            let Some(limit) = parse_bytes(&v) else {
                bail!("{LIMIT_VAR} = {v:?} is not a size (e.g. 8G, 512M or 1000000)");
            };
            self.check_against(limit, &format!("{LIMIT_VAR} allows"))?;
        }
        let (limit, of) = match available() {
            Some(a) => (a, "this machine has available"),
            None => (
                1 << 40,
                "this build allows where it cannot read the free memory",
            ),
        };
        self.check_against(limit, of)
    }

    fn check_against(&self, limit: u64, of: &str) -> Result<()> {
        let total = self.total();
        if total <= limit {
            return Ok(());
        }
        let parts: Vec<String> = self
            .parts
            .iter()
            .filter(|p| p.1 > 0)
            .map(|(w, b)| format!("{w}: {}", human(*b)))
            .collect();
        bail!(
            "this would allocate about {} ({}), more than the {} {of}",
            human(total),
            parts.join(", "),
            human(limit)
        )
    }
}

/// The environment variable that caps what [`Need::check`] accepts.
pub const LIMIT_VAR: &str = "LAGRASP_MEMORY_LIMIT";

/// `8G`, `512M`, `64K`, `1T` (powers of 1024) or plain bytes.
fn parse_bytes(v: &str) -> Option<u64> {
    let v = v.trim();
    let (num, shift) = match v.chars().last()?.to_ascii_uppercase() {
        'K' => (&v[..v.len() - 1], 10),
        'M' => (&v[..v.len() - 1], 20),
        'G' => (&v[..v.len() - 1], 30),
        'T' => (&v[..v.len() - 1], 40),
        _ => (v, 0),
    };
    num.trim().parse::<u64>().ok()?.checked_mul(1u64 << shift)
}

/// `MemAvailable` of /proc/meminfo in bytes (Linux), or `None`.
pub fn available() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Resident set size of this process in bytes (Linux `VmRSS`), or `None`.
pub fn rss() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = text.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// `bytes` as KiB, MiB, GiB or TiB with one decimal.
pub fn human(bytes: u64) -> String {
    let units = ["B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"];
    let mut v = bytes as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < units.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{bytes} B")
    } else {
        format!("{v:.1} {}", units[u])
    }
}

/// What `n` environments stepping and rendering need (worlds, draw lists, frames).
pub fn envs(what: &str, n: usize) -> Need {
    let mut need = Need::default();
    need.add(what, n as u64, ENV_BYTES + 2 * FRAME_LEN as u64);
    need
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_need_over_the_limit_is_refused_with_its_parts() {
        let mut n = Need::default();
        n.add("`envs` = 5000000", 5_000_000, ENV_BYTES)
            .add("`pixel_buffer` = 10", 10, 12_288);
        assert_eq!(n.total(), 5_000_000 * ENV_BYTES + 122_880);
        let e = n.check_against(16 << 30, "test").unwrap_err().to_string();
        assert!(
            e.contains("610.4 GiB")
                && e.contains("`envs` = 5000000: 610.4 GiB")
                && e.contains("16.0 GiB"),
            "{e}"
        );
        n.check_against(u64::MAX, "test").unwrap();
        // Saturating, never wrapping.
        let mut huge = Need::default();
        huge.add("x", u64::MAX, 2).add("y", 1, 1);
        assert_eq!(huge.total(), u64::MAX);
        assert_eq!(human(1536), "1.5 KiB");
        assert_eq!(parse_bytes("8G"), Some(8 << 30));
        assert_eq!(parse_bytes(" 512m "), Some(512 << 20));
        assert_eq!(parse_bytes("1000"), Some(1000));
        assert_eq!(parse_bytes("x"), None);
        assert_eq!(parse_bytes("99999999999T"), None);
        assert_eq!(human(12), "12 B");
    }
}

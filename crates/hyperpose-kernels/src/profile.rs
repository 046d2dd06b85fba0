//! A per-op profile of a training step: wall time and call count per named region.
//!
//! Off by default (one relaxed atomic load per region); `hyperpose bench train-step
//! --profile` turns it on. Regions nest freely; each reports its own inclusive time.
//!
//! ```
//! use hyperpose_kernels::profile;
//! profile::enable(true);
//! {
//!     let _g = profile::scope("example");
//! }
//! let report = profile::take();
//! assert_eq!(report[0].name, "example");
//! assert_eq!(report[0].calls, 1);
//! profile::enable(false);
//! ```

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::Instant;

static ENABLED: AtomicBool = AtomicBool::new(false);
static TABLE: Mutex<BTreeMap<&'static str, (f64, u64)>> = Mutex::new(BTreeMap::new());

/// Turns recording on or off.
pub fn enable(on: bool) {
    ENABLED.store(on, Ordering::Relaxed);
}

/// Whether recording is on.
pub fn enabled() -> bool {
    ENABLED.load(Ordering::Relaxed)
}

/// Times the region until the guard drops (nothing when recording is off).
pub fn scope(name: &'static str) -> Scope {
    Scope { name, start: if enabled() { Some(Instant::now()) } else { None } }
}

/// Times `f` as region `name`.
pub fn time<T>(name: &'static str, f: impl FnOnce() -> T) -> T {
    let _g = scope(name);
    f()
}

/// Guard returned by [`scope`].
#[must_use = "the region ends when the guard drops"]
pub struct Scope {
    name: &'static str,
    start: Option<Instant>,
}

impl Drop for Scope {
    fn drop(&mut self) {
        if let Some(start) = self.start {
            let dt = start.elapsed().as_secs_f64();
            let mut t = TABLE.lock().unwrap_or_else(|e| e.into_inner());
            let e = t.entry(self.name).or_insert((0.0, 0));
            e.0 += dt;
            e.1 += 1;
        }
    }
}

/// One region's totals.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Entry {
    /// Region name (e.g. `conv.fwd`).
    pub name: &'static str,
    /// Total seconds.
    pub seconds: f64,
    /// Times entered.
    pub calls: u64,
}

/// The recorded totals, largest first, and clears them.
pub fn take() -> Vec<Entry> {
    let mut t = TABLE.lock().unwrap_or_else(|e| e.into_inner());
    let mut v: Vec<Entry> =
        std::mem::take(&mut *t).into_iter().map(|(name, (seconds, calls))| Entry { name, seconds, calls }).collect();
    v.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
    v
}

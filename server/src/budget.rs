//! Device memory admission: every session reserves its estimated memory
//! ([`scout_slam::memory::estimate_session_memory`]) when it is created and releases it when it
//! ends; a session that would take the reservations past the budget is refused with
//! RESOURCE_EXHAUSTED.
//!
//! The budget is `scheduler.device_memory_budget_mb`, or with 0 derived at start-up: wgpu 30
//! reports no memory size for an adapter (only per-buffer limits), so a real GPU gets
//! [`DEFAULT_GPU_BUDGET_MB`] and the CPU path (no adapter, or a CPU driver, where mapping runs
//! on the fast CPU path in host memory) [`DEFAULT_CPU_BUDGET_MB`]; the log says which.

use std::collections::HashMap;
use std::sync::{Mutex, MutexGuard, PoisonError};

use scout_slam::gpu::AdapterSummary;
use scout_slam::memory::MemoryEstimate;

use crate::error::ServerError;
use crate::metrics::Metrics;

/// The budget of a real GPU when none is configured (an 8 GB card). Set the key to the card's
/// memory less what other processes use.
pub const DEFAULT_GPU_BUDGET_MB: u64 = 8192;

/// The budget of the CPU path when none is configured.
pub const DEFAULT_CPU_BUDGET_MB: u64 = 4096;

/// The configuration key of the budget, named in refusals.
pub const BUDGET_KEY: &str = "scheduler.device_memory_budget_mb";

const MIB: f64 = 1024.0 * 1024.0;

/// What the server learnt about its device at start-up.
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceProfile {
    /// The budget, bytes.
    pub budget_bytes: u64,
    /// Where the budget came from, for the log and refusals.
    pub source: String,
    /// A real (not CPU-driver) GPU adapter was found: mapping's `auto` maps every session, with
    /// the `paper` preset (else `cpu`).
    pub gpu: bool,
}

impl DeviceProfile {
    /// Settles the budget: `budget_mb` when non-zero, else the default of the device found.
    /// Probes the adapter only when sessions may map (without mapping no session touches a GPU,
    /// so the device is the CPU path). The probe asks the driver and blocks briefly.
    pub fn detect(budget_mb: u64, mapping: bool) -> Self {
        let adapter = mapping.then(AdapterSummary::probe);
        let gpu = match &adapter {
            Some(Ok(summary)) if !summary.is_cpu => Some(summary),
            _ => None,
        };
        let (mb, source) = match (budget_mb, gpu, &adapter) {
            (0, Some(summary), _) => (
                DEFAULT_GPU_BUDGET_MB,
                format!(
                    "default for a GPU ({} on {}; wgpu reports no memory size, largest buffer {} MiB)",
                    summary.name,
                    summary.backend,
                    summary.max_buffer_size / (1024 * 1024)
                ),
            ),
            (0, None, Some(Ok(summary))) => (
                DEFAULT_CPU_BUDGET_MB,
                format!("default for the CPU path (the only adapter, {}, is a CPU driver)", summary.name),
            ),
            (0, None, Some(Err(_))) => (DEFAULT_CPU_BUDGET_MB, "default for the CPU path (no GPU adapter)".to_string()),
            (0, None, None) => (DEFAULT_CPU_BUDGET_MB, "default for the CPU path (mapping is off)".to_string()),
            (mb, _, _) => (mb, "configured".to_string()),
        };
        tracing::info!(budget_mb = mb, %source, "device memory budget");
        Self { budget_bytes: mb * 1024 * 1024, source, gpu: gpu.is_some() }
    }
}

/// The reservations against the budget.
pub struct MemoryBudget {
    profile: DeviceProfile,
    reserved: Mutex<HashMap<String, u64>>,
    metrics: Metrics,
}

impl MemoryBudget {
    /// An empty reservation book for `profile`'s budget.
    pub fn new(profile: DeviceProfile, metrics: Metrics) -> Self {
        metrics.device_memory_budget_bytes.set(i64::try_from(profile.budget_bytes).unwrap_or(i64::MAX));
        metrics.device_memory_reserved_bytes.set(0);
        Self { profile, reserved: Mutex::new(HashMap::new()), metrics }
    }

    /// The device profile (budget and mapper preset).
    pub fn profile(&self) -> &DeviceProfile {
        &self.profile
    }

    fn lock(&self) -> MutexGuard<'_, HashMap<String, u64>> {
        // Insert and remove only; a panic cannot leave the map half-updated.
        self.reserved.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Bytes reserved by open sessions.
    pub fn reserved_bytes(&self) -> u64 {
        self.lock().values().sum()
    }

    /// Reserves `estimate` for session `id`, or refuses with RESOURCE_EXHAUSTED naming the
    /// estimate, the reservations and the key to raise.
    pub fn reserve(&self, id: &str, estimate: &MemoryEstimate) -> Result<(), ServerError> {
        let mut reserved = self.lock();
        let in_use: u64 = reserved.values().sum();
        let needed = estimate.total_bytes();
        let budget = self.profile.budget_bytes;
        if in_use.saturating_add(needed) > budget {
            drop(reserved);
            self.metrics.sessions_created.with_label_values(&["refused_memory"]).inc();
            return Err(ServerError::ResourceExhausted(format!(
                "device memory budget exhausted: this session needs an estimated {:.1} MiB (mapping {:.1} MiB for \
                 up to {} Gaussians, tracking {:.1} MiB); {:.1} MiB of the {:.1} MiB budget ({}) are reserved by open \
                 sessions. Close a session, or raise {BUDGET_KEY} (SCOUT_SCHEDULER_DEVICE_MEMORY_BUDGET_MB)",
                needed as f64 / MIB,
                estimate.mapping_bytes() as f64 / MIB,
                estimate.gaussians,
                estimate.tracker_bytes as f64 / MIB,
                in_use as f64 / MIB,
                budget as f64 / MIB,
                self.profile.source,
            )));
        }
        reserved.insert(id.to_string(), needed);
        let total = in_use + needed;
        drop(reserved);
        self.metrics.device_memory_reserved_bytes.set(i64::try_from(total).unwrap_or(i64::MAX));
        Ok(())
    }

    /// Releases session `id`'s reservation (nothing if it has none).
    pub fn release(&self, id: &str) {
        let mut reserved = self.lock();
        if reserved.remove(id).is_some() {
            let total: u64 = reserved.values().sum();
            drop(reserved);
            self.metrics.device_memory_reserved_bytes.set(i64::try_from(total).unwrap_or(i64::MAX));
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn estimate(mb: u64) -> MemoryEstimate {
        MemoryEstimate { tracker_bytes: mb * 1024 * 1024, ..MemoryEstimate::default() }
    }

    #[test]
    fn reserves_refuses_and_releases() {
        let profile = DeviceProfile { budget_bytes: 100 * 1024 * 1024, source: "configured".into(), gpu: false };
        let metrics = Metrics::new().unwrap();
        let budget = MemoryBudget::new(profile, metrics.clone());
        budget.reserve("a", &estimate(60)).unwrap();
        let refused = budget.reserve("b", &estimate(50)).unwrap_err();
        let message = refused.to_string();
        assert!(message.contains("50.0 MiB") && message.contains("60.0 MiB of the 100.0 MiB"), "{message}");
        assert!(message.contains(BUDGET_KEY), "{message}");
        assert_eq!(budget.reserved_bytes(), 60 * 1024 * 1024);
        assert_eq!(metrics.device_memory_reserved_bytes.get(), 60 * 1024 * 1024);
        budget.release("a");
        budget.release("a");
        budget.reserve("b", &estimate(50)).unwrap();
        assert_eq!(metrics.device_memory_reserved_bytes.get(), 50 * 1024 * 1024);
        assert_eq!(metrics.device_memory_budget_bytes.get(), 100 * 1024 * 1024);
    }

    #[test]
    fn a_configured_budget_needs_no_probe() {
        let profile = DeviceProfile::detect(64, false);
        assert_eq!(profile.budget_bytes, 64 * 1024 * 1024);
        assert_eq!(profile.source, "configured");
        assert!(!profile.gpu);
    }
}

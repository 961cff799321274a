//! The session manager: creates, finds, lists and closes sessions, enforcing ownership, the
//! tenant's quotas ([`crate::quotas`]), the session limit and the device memory budget
//! ([`crate::budget`]). With a shared checkpoint directory, finding a session this server does
//! not have resumes it from the directory when no other live server owns it ([`restore`]).

use std::collections::HashMap;
use std::sync::{Arc, Mutex, RwLock};
use std::time::Duration;

use scout_slam::memory::estimate_session_memory;
use tokio::sync::broadcast;

use crate::budget::{DeviceProfile, MemoryBudget};
use crate::clock::unix_ms;
use crate::config::{Config, MappingMode};
use crate::error::ServerError;
use crate::metrics::Metrics;
use crate::options::{Device, ResolvedPipeline, SessionOptions};
use crate::quotas::{Quotas, TenantUsage};
use crate::scheduler::Scheduler;
use crate::session::{ActorContext, OwnedEvent, SessionHandle};
use crate::spec::{InputKind, SessionInfo, SessionRequest, SessionSettings, SessionSpec};
use crate::wire;

/// The spec of a session with `settings` and `options` on a server with `config` and `device`:
/// the pipeline resolved and its memory estimated (creation and restore both start here).
pub(crate) fn session_spec(
    config: &Config,
    settings: SessionSettings,
    options: &SessionOptions,
    device: Device,
) -> Result<SessionSpec, ServerError> {
    let monocular = settings.input_kind == InputKind::Rgb;
    let resolved = ResolvedPipeline::resolve(config, options, monocular, device)?;
    let pipeline = resolved.pipeline_config(config);
    let mapper = pipeline.mapping.as_ref().and_then(|m| m.config.clone());
    let memory = estimate_session_memory(&settings.camera, &pipeline, mapper.as_ref());
    Ok(SessionSpec { settings, resolved, pipeline, memory })
}

mod restore;

/// Capacity of the event broadcast; a watcher that falls further behind skips events.
const EVENT_BUFFER: usize = 1024;

type SessionMap = Arc<RwLock<HashMap<String, SessionHandle>>>;

/// All open sessions of the server.
pub struct SessionManager {
    sessions: SessionMap,
    config: Config,
    context: ActorContext,
    events: broadcast::Sender<OwnedEvent>,
    budget: Arc<MemoryBudget>,
    quotas: Arc<Quotas>,
    /// This server's pod name (`pod_name`, else the host name).
    pod: String,
    /// Whether other servers share the checkpoint directory (`checkpoints.shared`).
    shared: bool,
    /// One gate per session id being resumed on first contact, so that two calls naming it at
    /// once resume it once.
    resuming: Mutex<HashMap<String, Arc<tokio::sync::Mutex<()>>>>,
}

impl SessionManager {
    /// A manager whose sessions run their engine work on `scheduler`.
    pub fn new(config: Config, scheduler: Scheduler, metrics: Metrics) -> Self {
        let profile =
            DeviceProfile::detect(config.scheduler.device_memory_budget_mb, config.mapping.enabled != MappingMode::Off);
        let budget = Arc::new(MemoryBudget::new(profile, metrics.clone()));
        let quotas = Arc::new(Quotas::new(config.quotas, metrics.clone()));
        let sessions: SessionMap = Arc::default();
        let (events, _) = broadcast::channel(EVENT_BUFFER);
        let on_exit = {
            let sessions = Arc::clone(&sessions);
            let metrics = metrics.clone();
            let scheduler = scheduler.clone();
            let budget = Arc::clone(&budget);
            let quotas = Arc::clone(&quotas);
            Arc::new(move |id: &str| {
                budget.release(id);
                quotas.forget_session(id);
                let removed = write(&sessions).remove(id).is_some();
                if removed {
                    metrics.sessions_active.dec();
                }
                scheduler.forget_session(id);
            })
        };
        let context = ActorContext {
            scheduler,
            metrics,
            events: events.clone(),
            idle_timeout: Duration::from_secs(config.sessions.idle_timeout_s),
            frame_queue: config.sessions.frame_queue,
            on_exit,
            checkpoints: None,
        };
        let pod = config.pod_name();
        Self { sessions, config, context, events, budget, quotas, pod, shared: false, resuming: Mutex::default() }
    }

    /// Opens a session owned by `owner`.
    pub async fn create(&self, owner: &str, request: SessionRequest) -> Result<SessionInfo, ServerError> {
        let spec = self.spec(request.settings, &request.options)?;
        let id = uuid::Uuid::new_v4().simple().to_string();
        // Shared checkpoints: owned before anything of it is written, so no other server can
        // take it. Claimed before the admission checks, whose lock must not wait on a disk.
        let mut claimed = self.claim_new(&id, owner).await?;
        let abandon = |claimed: &mut Option<crate::checkpoint::SessionLock>| {
            if let Some(lock) = claimed.take() {
                tokio::task::spawn_blocking(move || lock.abandon());
            }
        };
        let mut sessions = write(&self.sessions);
        // Under the sessions lock, so two creations of one tenant cannot both fit its last slot.
        if let Err(error) = self.quotas.admit_session(owner, usage_of(&sessions, owner), spec.memory.total_bytes()) {
            self.context.metrics.sessions_created.with_label_values(&["refused_quota"]).inc();
            abandon(&mut claimed);
            return Err(error);
        }
        if sessions.len() >= self.config.sessions.max_sessions {
            self.context.metrics.sessions_created.with_label_values(&["refused"]).inc();
            abandon(&mut claimed);
            return Err(ServerError::ResourceExhausted(format!(
                "session limit reached: {} sessions are open (sessions.max_sessions = {})",
                sessions.len(),
                self.config.sessions.max_sessions
            )));
        }
        if let Err(error) = self.budget.reserve(&id, &spec.memory) {
            abandon(&mut claimed);
            return Err(error);
        }
        let handle = match SessionHandle::spawn(id.clone(), owner.to_string(), spec, self.context.clone(), claimed) {
            Ok(handle) => handle,
            Err(error) => {
                self.budget.release(&id);
                return Err(error);
            }
        };
        let info = handle.info();
        sessions.insert(id, handle);
        drop(sessions);
        self.context.metrics.sessions_active.inc();
        self.context.metrics.sessions_created.with_label_values(&["created"]).inc();
        let event = wire::created_event(&info, unix_ms());
        let _ = self.events.send(OwnedEvent { owner: owner.to_string(), event });
        Ok(info)
    }

    /// What a session with `settings` asking for `options` runs on this server (new, or
    /// resumed from a checkpoint with its resolved pipeline as the options).
    fn spec(&self, settings: SessionSettings, options: &SessionOptions) -> Result<SessionSpec, ServerError> {
        session_spec(&self.config, settings, options, Device { gpu: self.budget.profile().gpu })
    }

    /// The session `id` if `owner` owns it, resuming it from a shared checkpoint directory when
    /// this server does not have it and no other live server owns it (which is UNAVAILABLE,
    /// naming that server); another tenant's session is not found.
    pub async fn find(&self, owner: &str, id: &str) -> Result<SessionHandle, ServerError> {
        match self.get(owner, id) {
            Err(ServerError::SessionNotFound(_)) if self.shared => self.resume_on_contact(owner, id).await,
            found => found,
        }
    }

    /// The session `id` if this server has it and `owner` owns it; another tenant's session is
    /// not found.
    pub fn get(&self, owner: &str, id: &str) -> Result<SessionHandle, ServerError> {
        read(&self.sessions)
            .get(id)
            .filter(|handle| handle.owner == owner)
            .cloned()
            .ok_or_else(|| ServerError::SessionNotFound(id.to_string()))
    }

    /// The sessions of `owner`, oldest first.
    pub fn list(&self, owner: &str) -> Vec<SessionInfo> {
        let mut infos: Vec<SessionInfo> =
            read(&self.sessions).values().filter(|h| h.owner == owner).map(SessionHandle::info).collect();
        infos.sort_by(|a, b| a.created_unix_ms.cmp(&b.created_unix_ms).then_with(|| a.id.cmp(&b.id)));
        infos
    }

    /// Closes a session after its queued frames and final optimisation; returns its final
    /// description and trajectory.
    pub async fn close(
        &self,
        owner: &str,
        id: &str,
        reason: &str,
    ) -> Result<(SessionInfo, Vec<scout_slam::pipeline::FrameResult>), ServerError> {
        let handle = self.find(owner, id).await?;
        handle.close(reason).await
    }

    /// Runs a session's final optimisation after its queued frames and keeps it open; returns
    /// its description and refined trajectory.
    pub async fn finish(
        &self,
        owner: &str,
        id: &str,
    ) -> Result<(SessionInfo, Vec<scout_slam::pipeline::FrameResult>), ServerError> {
        self.find(owner, id).await?.finish().await
    }

    /// Closes every session (server shutdown); with checkpoints on, checkpoints and releases
    /// them instead (drain), so the next server resumes them.
    /// All at once, so the grace period is not split between them; dropping the future stops
    /// waiting (the sessions' actors go on with what they were doing).
    pub async fn close_all(&self, reason: &str) {
        let handles: Vec<SessionHandle> = read(&self.sessions).values().cloned().collect();
        let suspend = self.context.checkpoints.is_some();
        let mut closing = tokio::task::JoinSet::new();
        for handle in handles {
            let reason = reason.to_string();
            closing.spawn(async move {
                if suspend {
                    let _ = handle.suspend().await;
                } else {
                    let _ = handle.close(&reason).await;
                }
            });
        }
        while closing.join_next().await.is_some() {}
    }

    /// Number of open sessions.
    pub fn len(&self) -> usize {
        read(&self.sessions).len()
    }

    /// True when no session is open.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Subscribes to session events.
    pub fn subscribe(&self) -> broadcast::Receiver<OwnedEvent> {
        self.events.subscribe()
    }

    /// The device memory budget and its reservations.
    pub fn budget(&self) -> &MemoryBudget {
        &self.budget
    }

    /// The tenants' quotas.
    pub fn quotas(&self) -> &Arc<Quotas> {
        &self.quotas
    }

    /// The configuration the manager runs with.
    pub fn config(&self) -> &Config {
        &self.config
    }

    /// This server's pod name, as `x-scout-pod` and owner records carry it.
    pub fn pod(&self) -> &str {
        &self.pod
    }
}

/// What `owner`'s open sessions hold, for its quotas.
fn usage_of(sessions: &HashMap<String, SessionHandle>, owner: &str) -> TenantUsage {
    sessions.values().filter(|h| h.owner == owner).fold(TenantUsage::default(), |usage, h| TenantUsage {
        sessions: usage.sessions + 1,
        reserved_bytes: usage.reserved_bytes + h.info().spec.memory.total_bytes(),
    })
}

fn lock<T>(mutex: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    // The map of resume gates is only inserted into and removed from; a panic leaves it whole.
    mutex.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn read(map: &SessionMap) -> std::sync::RwLockReadGuard<'_, HashMap<String, SessionHandle>> {
    map.read().unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn write(map: &SessionMap) -> std::sync::RwLockWriteGuard<'_, HashMap<String, SessionHandle>> {
    map.write().unwrap_or_else(|poisoned| poisoned.into_inner())
}

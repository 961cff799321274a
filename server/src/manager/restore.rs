//! Turning checkpoints on and resuming the sessions they hold when the server starts.
//!
//! Each session directory is read, its spec rebuilt from the manifest (the settings and
//! pipeline it was created with, resolved again under today's config so that a server that
//! forbids what it runs refuses it), its pipeline resumed on the blocking pool, its journal
//! replayed, and its actor started with the same id, owner and durable sequence. A directory
//! that cannot be restored is logged and left on disk for inspection; it never stops the server.

use scout_slam::pipeline::Pipeline;

use super::{SessionManager, write};
use crate::checkpoint::{CheckpointStore, LoadedSession};
use crate::error::ServerError;
use crate::session::SessionHandle;
use crate::spec::{SessionInfo, SessionSpec};

impl SessionManager {
    /// Sessions checkpoint into `store` from now on (call before creating any).
    pub fn with_checkpoints(mut self, store: CheckpointStore) -> Self {
        self.context.checkpoints = Some(store);
        self
    }

    /// Resumes every checkpointed session; returns how many came back.
    pub async fn restore_checkpoints(&self) -> usize {
        let Some(store) = self.context.checkpoints.clone() else { return 0 };
        let scanned = match tokio::task::spawn_blocking(move || store.scan()).await {
            Ok(scanned) => scanned,
            Err(error) => {
                tracing::error!(%error, "scanning the checkpoint directory failed");
                return 0;
            }
        };
        let mut restored = 0;
        for (dir, loaded) in scanned {
            let outcome = match loaded {
                Ok(loaded) => self.restore_one(loaded).await,
                Err(error) => Err(error.into()),
            };
            match outcome {
                Ok(info) => {
                    restored += 1;
                    tracing::info!(
                        session = %info.id,
                        tenant = %info.owner,
                        frames = info.frames_tracked,
                        last_durable_sequence = ?info.last_durable_sequence,
                        "session restored from its checkpoint"
                    );
                }
                Err(error) => {
                    tracing::error!(dir = %dir.display(), %error, "skipping a checkpoint that cannot be restored")
                }
            }
        }
        restored
    }

    async fn restore_one(&self, loaded: LoadedSession) -> Result<SessionInfo, ServerError> {
        let manifest = &loaded.manifest;
        if write(&self.sessions).len() >= self.config.sessions.max_sessions {
            return Err(ServerError::ResourceExhausted(format!(
                "session limit reached (sessions.max_sessions = {})",
                self.config.sessions.max_sessions
            )));
        }
        let mut spec: SessionSpec = self.spec(manifest.settings.clone(), &manifest.pipeline.to_options())?;
        manifest.apply(&mut spec);
        let (camera, config) = (spec.settings.camera, spec.pipeline.clone());
        // A restored session holds its memory like a new one; the budget may have shrunk since.
        self.budget.reserve(&manifest.id, &spec.memory)?;
        let id = manifest.id.clone();
        let gate = crate::session::map_gate(&self.context.scheduler, &id);
        let resumed = tokio::task::spawn_blocking(move || {
            let mut pipeline = Pipeline::resume_with_gate(
                camera,
                config,
                &loaded.state,
                &mut |k| loaded.keyframe(k),
                loaded.map().as_deref(),
                gate,
            )?;
            let replayed = pipeline.append_restored(&loaded.journal)?;
            if replayed > 0 {
                tracing::info!(frames = replayed, "frames after the checkpoint replayed from the journal");
            }
            Ok::<_, ServerError>((loaded, pipeline))
        })
        .await
        .map_err(|e| ServerError::Internal(format!("restoring a session panicked: {e}")))
        .and_then(|restored| restored);
        let (loaded, pipeline) = match resumed {
            Ok(resumed) => resumed,
            Err(error) => {
                self.budget.release(&id);
                return Err(error);
            }
        };
        let manifest = loaded.manifest;
        let handle = SessionHandle::start(
            manifest.id.clone(),
            manifest.owner.clone(),
            spec,
            pipeline,
            manifest.created_unix_ms,
            self.context.clone(),
        );
        let info = handle.info();
        write(&self.sessions).insert(manifest.id, handle);
        self.context.metrics.sessions_active.inc();
        self.context.metrics.sessions_created.with_label_values(&["restored"]).inc();
        Ok(info)
    }
}

//! The shared compute scheduler: every engine job of every session runs through it.
//!
//! Jobs wait in one queue per priority class (tracking before renders before mapping); inside
//! a class, sessions share the workers by deficit round-robin weighted by each session's
//! measured job cost, so a session with expensive frames cannot starve a cheap one. At most
//! `max_concurrent` jobs run at once, each on a dedicated engine worker thread: async code
//! never runs engine work itself, it awaits the job's result.
//!
//! Threads the engine owns (a session's mapping thread) do their work on their own thread but
//! still through the scheduler: [`Scheduler::grant`] queues a job whose run is a slot handed to
//! that thread, held until it drops the permit, and [`Scheduler::run_blocking`] wraps that for
//! a closure. The slot counts against `max_concurrent` and is charged to the session like any
//! job, so a mapping iteration never runs while tracking or a render waits.

use std::collections::{HashMap, VecDeque};
use std::panic::AssertUnwindSafe;
use std::sync::mpsc::sync_channel;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use scout_slam::compute::{ComputeGate, GateClosed, Grant, Permit};
use thiserror::Error;
use tokio::sync::oneshot;

use crate::metrics::Metrics;

/// Priority classes, highest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Priority {
    /// Tracking a frame: a capture client is waiting for its pose.
    Track = 0,
    /// Rendering the map for a viewer.
    Render = 1,
    /// Background map optimisation.
    Map = 2,
}

impl Priority {
    /// Every class, highest priority first.
    pub const ALL: [Priority; 3] = [Priority::Track, Priority::Render, Priority::Map];

    /// The metrics label of the class.
    pub fn label(self) -> &'static str {
        match self {
            Priority::Track => "track",
            Priority::Render => "render",
            Priority::Map => "map",
        }
    }
}

/// A job that did not produce a result.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum SchedulerError {
    /// The scheduler is shutting down and no longer runs jobs.
    #[error("the compute scheduler is shutting down")]
    ShuttingDown,
    /// The job panicked; the worker survived and goes on with other jobs.
    #[error("engine job panicked: {0}")]
    Panicked(String),
}

type Task = Box<dyn FnOnce() + Send + 'static>;

struct Job {
    task: Task,
    enqueued: Instant,
}

struct SessionQueue {
    jobs: VecDeque<Job>,
    deficit_ms: f64,
    /// Running estimate of this session's job cost in this class (EWMA of measured run time).
    cost_ms: f64,
}

#[derive(Default)]
struct ClassQueue {
    sessions: HashMap<String, SessionQueue>,
    /// Sessions with waiting jobs, in round-robin order.
    active: VecDeque<String>,
    waiting: usize,
}

struct State {
    classes: [ClassQueue; 3],
    shutting_down: bool,
    running: usize,
    completed: [u64; 3],
}

struct Inner {
    state: Mutex<State>,
    wake: Condvar,
    quantum_ms: f64,
    metrics: Metrics,
}

/// Cloneable handle to the scheduler; workers stop when [`Scheduler::shutdown`] is called.
#[derive(Clone)]
pub struct Scheduler {
    inner: Arc<Inner>,
}

/// A snapshot of the scheduler's queues, for tests and status pages.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SchedulerSnapshot {
    /// Waiting jobs per class, in [`Priority::ALL`] order.
    pub waiting: [usize; 3],
    /// Jobs running now.
    pub running: usize,
    /// Jobs finished since start, per class, in [`Priority::ALL`] order.
    pub completed: [u64; 3],
}

const COST_SMOOTHING: f64 = 0.3;

impl Scheduler {
    /// Starts `max_concurrent` worker threads.
    pub fn new(max_concurrent: usize, quantum_ms: f64, metrics: Metrics) -> std::io::Result<Self> {
        let inner = Arc::new(Inner {
            state: Mutex::new(State {
                classes: Default::default(),
                shutting_down: false,
                running: 0,
                completed: [0; 3],
            }),
            wake: Condvar::new(),
            quantum_ms,
            metrics,
        });
        for index in 0..max_concurrent.max(1) {
            let inner = Arc::clone(&inner);
            std::thread::Builder::new().name(format!("scout-engine-{index}")).spawn(move || worker(&inner))?;
        }
        Ok(Self { inner })
    }

    /// Runs `job` for `session` in class `priority` on an engine thread and returns its result.
    pub async fn run<T, F>(&self, priority: Priority, session: &str, job: F) -> Result<T, SchedulerError>
    where
        T: Send + 'static,
        F: FnOnce() -> T + Send + 'static,
    {
        let (reply, result) = oneshot::channel();
        let task: Task = Box::new(move || {
            let outcome = std::panic::catch_unwind(AssertUnwindSafe(job)).map_err(|panic| {
                let message = panic
                    .downcast_ref::<&str>()
                    .map(|s| (*s).to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into());
                SchedulerError::Panicked(message)
            });
            // The caller may have gone away (client disconnected); the result is then unneeded.
            let _ = reply.send(outcome);
        });
        self.submit(priority, session, task)?;
        result.await.map_err(|_| SchedulerError::ShuttingDown)?
    }

    /// Queues a slot for work that runs on the caller's own thread: when its turn comes, a
    /// worker hands `grant` a [`Permit`] and stays occupied (and charged to `session`) until the
    /// permit is dropped. A scheduler that is shutting down gives [`GateClosed`].
    pub fn grant(&self, priority: Priority, session: &str, grant: Grant) {
        let slot = Arc::new(Mutex::new(Some(grant)));
        let in_task = Arc::clone(&slot);
        let task: Task = Box::new(move || {
            let Some(grant) = in_task.lock().unwrap_or_else(|poisoned| poisoned.into_inner()).take() else {
                return;
            };
            let (release, released) = sync_channel::<()>(1);
            grant.give(Ok(Permit::releasing(release)));
            // Returns when the holder drops the permit (the sender), which ends the job.
            let _ = released.recv();
        });
        if self.submit(priority, session, task).is_err() {
            // Refused: the grant (still in the slot) learns it now. A task dropped unrun at
            // shutdown drops its grant, which reports the same.
            let grant = slot.lock().unwrap_or_else(|poisoned| poisoned.into_inner()).take();
            if let Some(grant) = grant {
                grant.give(Err(GateClosed));
            }
        }
    }

    /// Runs `job` on the calling (non-async, non-worker) thread once the scheduler grants it a
    /// slot of `priority` for `session`, and returns its result. Must not be called from inside
    /// a scheduler job: that job's slot would wait for another.
    pub fn run_blocking<T>(
        &self,
        priority: Priority,
        session: &str,
        job: impl FnOnce() -> T,
    ) -> Result<T, SchedulerError> {
        let (deliver, delivered) = sync_channel(1);
        self.grant(
            priority,
            session,
            Grant::new(move |outcome| {
                let _ = deliver.send(outcome);
            }),
        );
        let _permit =
            delivered.recv().map_err(|_| SchedulerError::ShuttingDown)?.map_err(|_| SchedulerError::ShuttingDown)?;
        Ok(job())
    }

    fn submit(&self, priority: Priority, session: &str, task: Task) -> Result<(), SchedulerError> {
        let mut state = self.lock();
        if state.shutting_down {
            return Err(SchedulerError::ShuttingDown);
        }
        let quantum = self.inner.quantum_ms;
        let class = &mut state.classes[priority as usize];
        let queue = class.sessions.entry(session.to_string()).or_insert_with(|| SessionQueue {
            jobs: VecDeque::new(),
            deficit_ms: 0.0,
            cost_ms: quantum,
        });
        if queue.jobs.is_empty() {
            class.active.push_back(session.to_string());
        }
        queue.jobs.push_back(Job { task, enqueued: Instant::now() });
        class.waiting += 1;
        self.inner.metrics.scheduler_queue_depth.with_label_values(&[priority.label()]).set(class.waiting as i64);
        drop(state);
        self.inner.wake.notify_one();
        Ok(())
    }

    /// Forgets a closed session's cost history and its metrics series.
    pub fn forget_session(&self, session: &str) {
        // The per-session series go with the session, so label cardinality stays bounded.
        for class in Priority::ALL {
            let _ = self.inner.metrics.session_compute_us.remove_label_values(&[session, class.label()]);
        }
        let mut state = self.lock();
        for class in &mut state.classes {
            if class.sessions.get(session).is_some_and(|q| q.jobs.is_empty()) {
                class.sessions.remove(session);
            }
        }
    }

    /// Waiting and running job counts.
    pub fn snapshot(&self) -> SchedulerSnapshot {
        let state = self.lock();
        SchedulerSnapshot {
            waiting: [state.classes[0].waiting, state.classes[1].waiting, state.classes[2].waiting],
            running: state.running,
            completed: state.completed,
        }
    }

    /// Stops accepting jobs; waiting jobs are dropped (their callers get `ShuttingDown`) and the
    /// workers exit after their current job.
    pub fn shutdown(&self) {
        let mut state = self.lock();
        state.shutting_down = true;
        for class in &mut state.classes {
            class.sessions.clear();
            class.active.clear();
            class.waiting = 0;
        }
        drop(state);
        self.inner.wake.notify_all();
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        lock(&self.inner.state)
    }
}

/// The compute gate of one session's engine-owned thread (its mapper): every unit of work is a
/// slot of class `priority` charged to the session.
pub struct SessionGate {
    scheduler: Scheduler,
    session: String,
    priority: Priority,
}

impl SessionGate {
    /// A gate whose units are `priority` slots of `session` on `scheduler`.
    pub fn new(scheduler: Scheduler, session: String, priority: Priority) -> Self {
        Self { scheduler, session, priority }
    }
}

impl ComputeGate for SessionGate {
    fn request(&self, grant: Grant) {
        self.scheduler.grant(self.priority, &self.session, grant);
    }
}

fn lock(state: &Mutex<State>) -> MutexGuard<'_, State> {
    // A panic while holding the lock cannot leave the queues half-updated (jobs run outside
    // the lock), so a poisoned lock is still consistent.
    state.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// Picks the next job: the highest non-empty class, then deficit round-robin inside it.
fn next_job(state: &mut State, quantum_ms: f64) -> Option<(Priority, String, Job)> {
    for priority in Priority::ALL {
        let class = &mut state.classes[priority as usize];
        // Every pass over a session adds a quantum, so this ends within
        // max(cost)/quantum rounds of the active list.
        while let Some(session) = class.active.front().cloned() {
            let Some(queue) = class.sessions.get_mut(&session) else {
                class.active.pop_front();
                continue;
            };
            let Some(_) = queue.jobs.front() else {
                class.active.pop_front();
                queue.deficit_ms = 0.0;
                continue;
            };
            if queue.deficit_ms < queue.cost_ms {
                queue.deficit_ms += quantum_ms;
                class.active.rotate_left(1);
                continue;
            }
            queue.deficit_ms -= queue.cost_ms;
            let job = queue.jobs.pop_front()?;
            if queue.jobs.is_empty() {
                queue.deficit_ms = 0.0;
                class.active.pop_front();
            }
            class.waiting -= 1;
            return Some((priority, session, job));
        }
    }
    None
}

fn worker(inner: &Inner) {
    loop {
        let (priority, session, job) = {
            let mut state = lock(&inner.state);
            loop {
                if state.shutting_down {
                    return;
                }
                if let Some(next) = next_job(&mut state, inner.quantum_ms) {
                    state.running += 1;
                    let waiting = state.classes[next.0 as usize].waiting;
                    inner.metrics.scheduler_queue_depth.with_label_values(&[next.0.label()]).set(waiting as i64);
                    break next;
                }
                state = inner.wake.wait(state).unwrap_or_else(|poisoned| poisoned.into_inner());
            }
        };
        let label = priority.label();
        inner.metrics.scheduler_wait.with_label_values(&[label]).observe(job.enqueued.elapsed().as_secs_f64());
        let started = Instant::now();
        (job.task)();
        let elapsed = started.elapsed();
        inner.metrics.scheduler_run.with_label_values(&[label]).observe(elapsed.as_secs_f64());
        inner
            .metrics
            .session_compute_us
            .with_label_values(&[session.as_str(), label])
            .inc_by(u64::try_from(elapsed.as_micros()).unwrap_or(u64::MAX));
        let mut state = lock(&inner.state);
        state.running -= 1;
        state.completed[priority as usize] += 1;
        if let Some(queue) = state.classes[priority as usize].sessions.get_mut(&session) {
            let measured_ms = duration_ms(elapsed).max(0.01);
            queue.cost_ms = (1.0 - COST_SMOOTHING) * queue.cost_ms + COST_SMOOTHING * measured_ms;
        }
    }
}

fn duration_ms(duration: Duration) -> f64 {
    duration.as_secs_f64() * 1e3
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    fn scheduler(workers: usize) -> Scheduler {
        Scheduler::new(workers, 1.0, Metrics::new().unwrap()).unwrap()
    }

    /// Blocks the single worker until released, so tests can fill the queues deterministically.
    fn block_worker(s: &Scheduler) -> std::sync::mpsc::SyncSender<()> {
        let (release, gate) = std::sync::mpsc::sync_channel::<()>(1);
        let (started_tx, started_rx) = std::sync::mpsc::sync_channel::<()>(1);
        let task: Task = Box::new(move || {
            let _ = started_tx.send(());
            let _ = gate.recv();
        });
        s.submit(Priority::Track, "blocker", task).unwrap();
        started_rx.recv().unwrap();
        release
    }

    #[tokio::test]
    async fn runs_jobs_and_returns_results() {
        let s = scheduler(2);
        let value = s.run(Priority::Track, "a", || 6 * 7).await.unwrap();
        assert_eq!(value, 42);
        s.shutdown();
    }

    #[tokio::test]
    async fn panics_are_contained() {
        let s = scheduler(1);
        let err = s.run(Priority::Track, "a", || -> u32 { panic!("boom") }).await.unwrap_err();
        assert_eq!(err, SchedulerError::Panicked("boom".into()));
        assert_eq!(s.run(Priority::Track, "a", || 1).await.unwrap(), 1);
        s.shutdown();
    }

    #[tokio::test]
    async fn higher_classes_run_first() {
        let s = scheduler(1);
        let release = block_worker(&s);
        let order = Arc::new(Mutex::new(Vec::new()));
        let mut handles = Vec::new();
        for (i, priority) in [Priority::Map, Priority::Render, Priority::Track, Priority::Map].into_iter().enumerate() {
            let order = Arc::clone(&order);
            let s2 = s.clone();
            handles.push(tokio::spawn(async move {
                s2.run(priority, "x", move || order.lock().unwrap().push((i, priority))).await.unwrap()
            }));
            while s.snapshot().waiting.iter().sum::<usize>() < i + 1 {
                tokio::task::yield_now().await;
            }
        }
        release.send(()).unwrap();
        for h in handles {
            h.await.unwrap();
        }
        let order: Vec<Priority> = order.lock().unwrap().iter().map(|(_, p)| *p).collect();
        assert_eq!(order, vec![Priority::Track, Priority::Render, Priority::Map, Priority::Map]);
        s.shutdown();
    }

    #[tokio::test]
    async fn sessions_share_a_class_fairly() {
        // Session "heavy" queues 20 jobs before "light" queues 5; with round-robin the light
        // session's jobs all finish long before the heavy session's backlog is drained.
        let s = scheduler(1);
        let release = block_worker(&s);
        let order = Arc::new(Mutex::new(Vec::new()));
        let mut handles = Vec::new();
        let mut queued = 0;
        for (session, count) in [("heavy", 20), ("light", 5)] {
            for _ in 0..count {
                let order = Arc::clone(&order);
                let s2 = s.clone();
                handles.push(tokio::spawn(async move {
                    s2.run(Priority::Track, session, move || order.lock().unwrap().push(session)).await.unwrap()
                }));
                queued += 1;
                while s.snapshot().waiting[0] < queued {
                    tokio::task::yield_now().await;
                }
            }
        }
        release.send(()).unwrap();
        for h in handles {
            h.await.unwrap();
        }
        let order = order.lock().unwrap();
        let last_light = order.iter().rposition(|s| *s == "light").unwrap();
        assert!(last_light < 12, "light session finished at position {last_light}: {order:?}");
    }

    #[tokio::test]
    async fn many_sessions_concurrently_all_complete_within_the_concurrency_limit() {
        let s = scheduler(3);
        let running = Arc::new(AtomicUsize::new(0));
        let peak = Arc::new(AtomicUsize::new(0));
        let mut handles = Vec::new();
        for session in 0..32 {
            for _ in 0..4 {
                let (s2, running, peak) = (s.clone(), Arc::clone(&running), Arc::clone(&peak));
                handles.push(tokio::spawn(async move {
                    s2.run(Priority::Track, &format!("s{session}"), move || {
                        let now = running.fetch_add(1, Ordering::SeqCst) + 1;
                        peak.fetch_max(now, Ordering::SeqCst);
                        std::thread::sleep(Duration::from_millis(1));
                        running.fetch_sub(1, Ordering::SeqCst);
                    })
                    .await
                    .unwrap()
                }));
            }
        }
        for h in handles {
            h.await.unwrap();
        }
        assert!(peak.load(Ordering::SeqCst) <= 3);
        // A worker counts itself idle just after it hands back the result.
        while s.snapshot().running > 0 {
            tokio::task::yield_now().await;
        }
        assert_eq!(s.snapshot(), SchedulerSnapshot { waiting: [0, 0, 0], running: 0, completed: [128, 0, 0] });
    }

    fn push_label(order: &Arc<Mutex<Vec<String>>>, label: &str) -> Task {
        let (order, label) = (Arc::clone(order), label.to_string());
        Box::new(move || order.lock().unwrap().push(label))
    }

    #[test]
    fn map_slots_yield_to_track_and_render_jobs_queued_meanwhile() {
        // A mapping thread does three units through `run_blocking` on the only worker; while its
        // first unit runs, a track and a render job arrive. They run before its second unit.
        let s = scheduler(1);
        let order = Arc::new(Mutex::new(Vec::new()));
        let (in_unit, unit_started) = std::sync::mpsc::sync_channel::<()>(1);
        let (go, proceed) = std::sync::mpsc::sync_channel::<()>(1);
        let mapper = {
            let (s, order) = (s.clone(), Arc::clone(&order));
            std::thread::spawn(move || {
                for unit in 0..3 {
                    s.run_blocking(Priority::Map, "mapper", || {
                        order.lock().unwrap().push(format!("map{unit}"));
                        if unit == 0 {
                            in_unit.send(()).unwrap();
                            proceed.recv().unwrap();
                        }
                    })
                    .unwrap();
                }
            })
        };
        unit_started.recv().unwrap();
        s.submit(Priority::Render, "viewer", push_label(&order, "render")).unwrap();
        s.submit(Priority::Track, "camera", push_label(&order, "track")).unwrap();
        assert_eq!(s.snapshot().waiting, [1, 1, 0]);
        assert_eq!(s.snapshot().running, 1, "the map unit holds the worker");
        go.send(()).unwrap();
        mapper.join().unwrap();
        while s.snapshot().running > 0 {
            std::thread::yield_now();
        }
        assert_eq!(*order.lock().unwrap(), ["map0", "track", "render", "map1", "map2"]);
        assert_eq!(s.snapshot().completed, [1, 1, 3]);
        s.shutdown();
    }

    #[test]
    fn a_slot_waiting_at_shutdown_is_refused_not_lost() {
        let s = scheduler(1);
        let release = block_worker(&s);
        let waiter = {
            let s = s.clone();
            std::thread::spawn(move || s.run_blocking(Priority::Map, "mapper", || 1))
        };
        while s.snapshot().waiting[2] == 0 {
            std::thread::yield_now();
        }
        s.shutdown();
        assert_eq!(waiter.join().unwrap(), Err(SchedulerError::ShuttingDown));
        release.send(()).unwrap();
        assert_eq!(s.run_blocking(Priority::Map, "mapper", || 1), Err(SchedulerError::ShuttingDown));
    }

    #[tokio::test]
    async fn shutdown_refuses_new_jobs() {
        let s = scheduler(1);
        s.shutdown();
        assert_eq!(s.run(Priority::Track, "a", || 1).await.unwrap_err(), SchedulerError::ShuttingDown);
    }
}

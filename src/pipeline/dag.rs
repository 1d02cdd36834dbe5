//! The actor runtime that runs the stage graph ([`super::graph::STAGES`]).
//!
//! Every stage is an actor: a tokio future that awaits its typed inputs ([`Input`], the
//! [`Port`]s of its upstream actors), then runs the stage's computation on an OS thread of
//! its own inside the job's rayon pool, and publishes its value on its port. Actors whose
//! inputs are ready run at the same time: after the kernel, `eigen` and `dub` stream the
//! chunks together; after the diffusion map, `segment` and `medialize`.
//!
//! Why this shape:
//! - tokio drives the graph (awaiting inputs, ordering, failure) on one current-thread
//!   runtime, and never blocks: the computations are CPU-bound rayon work, which belongs on
//!   threads of its own, not on the async executor.
//! - The threads are scoped ([`std::thread::scope`]), so stages borrow the job and their
//!   inputs instead of cloning everything into `'static` closures.
//! - Memory: each stage reserves its estimated peak from the job's budget before it
//!   computes ([`super::Runner::plan_memory`]); a stage whose reservation does not fit next
//!   to the running ones waits, one that cannot fit at all (beside what the runner holds,
//!   [`super::Runner::hold`]) fails before it starts.
//!
//! - Values are released as soon as they can be: a port counts the actors that read it (the
//!   registry's edges), and when the last of them has ended (computed, failed or been
//!   skipped) the port drops its value. What the runner counted against the budget for it
//!   ([`super::Runner::hold`]) is given back when the value goes (`job::Kept`), so the
//!   eigenvectors, for one, do not weigh on the stages after the diffusion map.
//!
//! Results never depend on the schedule: a stage's value depends on its inputs only, and
//! the manifest is a map saved whole under a lock, so concurrent commits give the same file.
//!
//! Under MPI ([`crate::cluster`]) the actors run one after another in the order of
//! [`super::graph::STAGES`]: every rank must enter the stages' collectives in the same
//! order, and two stages interleaving collectives on one communicator could deadlock.
//! (Concurrent stages under MPI would need a duplicated communicator per stage; the ranks
//! already parallelise within each stage.)
//!
//! With fault injection on ([`crate::faults::active`]) the graph is serial as well, so that
//! the crash tests' kill points are reproducible; a test compares a concurrent run's bytes
//! with theirs.
//!
//! A failing stage stops the graph: actors not yet started do not start, those waiting on
//! it end, running ones finish (their work is committed and reused by the next run), and
//! the first error is the run's error.

use std::collections::BTreeMap;
use std::future::Future;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};

use tokio::sync::{oneshot, watch};

use super::graph::{Stage, STAGES};
use crate::error::{Error, Result};

/// A published value, held until the port's last reader is done with it.
struct Published<T> {
    value: Mutex<Option<Arc<T>>>,
}

impl<T> Published<T> {
    fn value(&self) -> Option<Arc<T>> {
        self.value
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .clone()
    }

    fn release(&self) {
        let value = self
            .value
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .take();
        // Dropped here, outside the lock.
        drop(value);
    }
}

/// Where an actor publishes its value: the port of one stage.
pub struct Port<T> {
    stage: Stage,
    tx: watch::Sender<Option<Arc<Published<T>>>>,
    readers_left: Arc<AtomicUsize>,
}

/// An actor's input: the value of the upstream stage [`Input::stage`], once it is published.
pub struct Input<T> {
    stage: Stage,
    rx: watch::Receiver<Option<Arc<Published<T>>>>,
    /// The actors reading this port that have not ended yet.
    readers_left: Arc<AtomicUsize>,
}

impl<T> Clone for Input<T> {
    fn clone(&self) -> Self {
        Input {
            stage: self.stage,
            rx: self.rx.clone(),
            readers_left: self.readers_left.clone(),
        }
    }
}

/// The port of `stage` and an input on it (clone the input for every actor that reads it).
/// The value is dropped once every actor that the registry says reads `stage` has ended.
pub fn port<T>(stage: Stage) -> (Port<T>, Input<T>) {
    let readers = STAGES.iter().filter(|s| s.reads.contains(&stage)).count();
    let (tx, rx) = watch::channel(None);
    let readers_left = Arc::new(AtomicUsize::new(readers));
    (
        Port {
            stage,
            tx,
            readers_left: readers_left.clone(),
        },
        Input {
            stage,
            rx,
            readers_left,
        },
    )
}

impl<T> Port<T> {
    /// Publish `value`. When every reader has already ended (after a failure upstream of
    /// them, or when the stage has none), nobody will read it and it is dropped at once.
    fn publish(&self, value: T) {
        let published = Arc::new(Published {
            value: Mutex::new(Some(Arc::new(value))),
        });
        self.tx.send_replace(Some(published.clone()));
        // A reader that ended before this found nothing to release.
        if self.readers_left.load(Ordering::Acquire) == 0 {
            published.release();
        }
    }
}

impl<T> Input<T> {
    /// The stage whose value this is.
    pub fn stage(&self) -> Stage {
        self.stage
    }

    /// The value, once published; `None` when the producer ended without one (it failed or
    /// a stage upstream of it did).
    pub async fn get(mut self) -> Option<Arc<T>> {
        let published = self.rx.wait_for(Option::is_some).await.ok()?.clone()?;
        published.value()
    }

    /// The value if it has been published and not yet released.
    pub fn peek(&self) -> Option<Arc<T>> {
        self.rx.borrow().as_ref().and_then(|p| p.value())
    }

    /// The actor holding this input has ended: when it was the port's last reader, the
    /// port's value is dropped.
    fn done(&self) {
        let last = self
            .readers_left
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |n| n.checked_sub(1))
            == Ok(1);
        if last {
            if let Some(p) = self.rx.borrow().as_ref() {
                p.release();
            }
        }
    }
}

/// What an actor reads: no input `()`, one [`Input`], or a tuple of them. The graph checks the
/// stages they come from against the registry's [`super::graph::StageSpec::reads`] before the
/// actor runs, so the wiring of [`super::job`] cannot drift from [`STAGES`].
pub trait Inputs: Clone {
    /// The values, in the order of the inputs.
    type Values;

    /// The stages the inputs come from, in order.
    fn stages(&self) -> Vec<Stage>;

    /// All the values, once published; `None` when one producer ended without one.
    fn get(self) -> impl Future<Output = Option<Self::Values>>;

    /// The reading actor has ended (each input counts one reader less).
    fn done(&self);
}

impl Inputs for () {
    type Values = ();

    fn stages(&self) -> Vec<Stage> {
        vec![]
    }

    async fn get(self) -> Option<()> {
        Some(())
    }

    fn done(&self) {}
}

impl<A> Inputs for Input<A> {
    type Values = Arc<A>;

    fn stages(&self) -> Vec<Stage> {
        vec![self.stage]
    }

    fn get(self) -> impl Future<Output = Option<Arc<A>>> {
        Input::get(self)
    }

    fn done(&self) {
        Input::done(self);
    }
}

/// [`Inputs`] for tuples of [`Input`]s: the values in the same order, awaited one by one.
macro_rules! tuple_inputs {
    ($($t:ident $v:ident),+) => {
        impl<$($t),+> Inputs for ($(Input<$t>,)+) {
            type Values = ($(Arc<$t>,)+);

            fn stages(&self) -> Vec<Stage> {
                let ($($v,)+) = self;
                vec![$($v.stage),+]
            }

            async fn get(self) -> Option<Self::Values> {
                let ($($v,)+) = self;
                Some(($($v.get().await?,)+))
            }

            fn done(&self) {
                let ($($v,)+) = self;
                $($v.done();)+
            }
        }
    };
}

tuple_inputs!(A a, B b);
tuple_inputs!(A a, B b, C c);
tuple_inputs!(A a, B b, C c, D d);
tuple_inputs!(A a, B b, C c, D d, E e);
tuple_inputs!(A a, B b, C c, D d, E e, F f);

/// Whether an actor of `stage` that reads `reads` and publishes on the port of `publishes`
/// follows the registry: an error naming the difference otherwise (a wiring mistake, caught
/// by the first run of the job, which every integration test is).
fn check_wiring(stage: Stage, reads: &[Stage], publishes: Stage) -> Result<()> {
    let mut got = reads.to_vec();
    got.sort();
    got.dedup();
    let mut want = stage.spec().reads.to_vec();
    want.sort();
    if publishes != stage || got.len() != reads.len() || got != want {
        let names = |s: &[Stage]| s.iter().map(|s| s.name()).collect::<Vec<_>>().join(", ");
        return Err(Error::Numerical {
            stage: stage.name().into(),
            reason: format!(
                "the job wires it to read [{}] and publish as `{}`; the stage registry says \
                 it reads [{}]",
                names(reads),
                publishes.name(),
                names(want.as_slice())
            ),
        });
    }
    Ok(())
}

/// The running graph: where actors run their computations and record failures.
pub struct Dag<'scope, 'env> {
    rt: tokio::runtime::Runtime,
    scope: &'scope std::thread::Scope<'scope, 'env>,
    pool: &'env rayon::ThreadPool,
    serial: bool,
    ended: BTreeMap<Stage, watch::Sender<bool>>,
    failure: Mutex<Option<Error>>,
}

impl<'scope, 'env> Dag<'scope, 'env> {
    /// A graph whose computations run on threads of `scope` inside `pool`; `serial` runs the
    /// actors one at a time in the order of [`STAGES`] (under MPI).
    fn new(
        rt: tokio::runtime::Runtime,
        scope: &'scope std::thread::Scope<'scope, 'env>,
        pool: &'env rayon::ThreadPool,
        serial: bool,
    ) -> Self {
        let ended = STAGES
            .iter()
            .map(|s| (s.stage, watch::channel(false).0))
            .collect();
        Dag {
            rt,
            scope,
            pool,
            serial,
            ended,
            failure: Mutex::new(None),
        }
    }

    /// The actor of `stage`: awaits `inputs` (the stages [`super::graph::StageSpec::reads`]
    /// names; nothing runs when an upstream actor failed), runs `work` on their values, and
    /// publishes the value on `out`, the stage's port.
    pub async fn actor<I, T>(
        &self,
        stage: Stage,
        inputs: I,
        out: Port<T>,
        work: impl FnOnce(I::Values) -> Result<T> + Send + 'scope,
    ) where
        I: Inputs,
        I::Values: Send + 'scope,
        T: Send + Sync + 'scope,
    {
        self.turn(stage).await;
        if let Err(e) = check_wiring(stage, &inputs.stages(), out.stage) {
            self.fail(e);
        }
        let reading = inputs.clone();
        let inputs = if self.failed() {
            None
        } else {
            inputs.get().await
        };
        if let Some(inputs) = inputs.filter(|_| !self.failed()) {
            let (tx, rx) = oneshot::channel();
            let pool = self.pool;
            self.scope.spawn(move || {
                let _ = tx.send(pool.install(|| work(inputs)));
            });
            let result = rx.await;
            // The work is over and its inputs dropped: what only it still read goes now.
            reading.done();
            match result {
                Ok(Ok(value)) => out.publish(value),
                Ok(Err(e)) => self.fail(e),
                // The thread panicked; the scope re-raises the panic when it joins.
                Err(_) => self.fail(Error::Numerical {
                    stage: stage.name().into(),
                    reason: "the stage panicked".into(),
                }),
            }
        } else {
            reading.done();
        }
        drop(out);
        self.ended[&stage].send_replace(true);
    }

    /// Drive `actors` (the graph's actors, joined) to the end.
    pub fn block_on<F: Future>(&self, actors: F) -> F::Output {
        self.rt.block_on(actors)
    }

    /// [`Dag::actor`] when `enabled` (the graph's [`super::graph::enabled`] for the job), else
    /// [`Dag::skip`]: the one shape of an optional stage. The wiring is checked either way;
    /// `inputs` is not awaited when the stage is skipped.
    pub async fn actor_if<I, T>(
        &self,
        enabled: bool,
        stage: Stage,
        inputs: I,
        out: Port<T>,
        work: impl FnOnce(I::Values) -> Result<T> + Send + 'scope,
    ) where
        I: Inputs,
        I::Values: Send + 'scope,
        T: Send + Sync + 'scope,
    {
        if enabled {
            self.actor(stage, inputs, out, work).await;
        } else {
            if let Err(e) = check_wiring(stage, &inputs.stages(), out.stage) {
                self.fail(e);
            }
            self.skip(stage).await;
            inputs.done();
        }
    }

    /// A stage the job switches off: it only ends (so that a serial graph moves on).
    pub async fn skip(&self, stage: Stage) {
        self.turn(stage).await;
        self.ended[&stage].send_replace(true);
    }

    /// The run's outcome: the first failure, if any.
    ///
    /// # Errors
    /// The first stage error.
    pub fn outcome(self) -> Result<()> {
        match self
            .failure
            .into_inner()
            .unwrap_or_else(PoisonError::into_inner)
        {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// In a serial graph, wait until the stage before `stage` in [`STAGES`] has ended.
    async fn turn(&self, stage: Stage) {
        if !self.serial {
            return;
        }
        if let Some(before) = (stage as usize).checked_sub(1) {
            let mut ended = self.ended[&STAGES[before].stage].subscribe();
            // The sender lives as long as the graph: `Err` cannot happen.
            let _ = ended.wait_for(|&e| e).await;
        }
    }

    fn failed(&self) -> bool {
        self.failure
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .is_some()
    }

    fn fail(&self, e: Error) {
        let mut first = self.failure.lock().unwrap_or_else(PoisonError::into_inner);
        if first.is_none() {
            *first = Some(e);
        }
    }
}

/// Run `graph`, which joins the actors on [`Dag::block_on`], on a current-thread tokio
/// runtime inside a thread scope (the stages' threads end before this returns).
///
/// # Errors
/// The first stage error.
pub fn run<'env>(
    pool: &'env rayon::ThreadPool,
    serial: bool,
    graph: impl for<'a, 'scope> FnOnce(&'a Dag<'scope, 'env>),
) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .build()
        .map_err(|e| Error::Numerical {
            stage: "runtime".into(),
            reason: format!("cannot start the tokio runtime: {e}"),
        })?;
    std::thread::scope(|scope| {
        let dag = Dag::new(rt, scope, pool, serial);
        graph(&dag);
        dag.outcome()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::{Condvar, Mutex};
    use std::time::Duration;

    /// A meeting point for `n` threads that gives up after a timeout instead of hanging:
    /// `arrive` is true when all `n` arrived in time.
    struct Meeting {
        n: usize,
        arrived: Mutex<usize>,
        all_here: Condvar,
    }

    impl Meeting {
        fn new(n: usize) -> Self {
            Meeting {
                n,
                arrived: Mutex::new(0),
                all_here: Condvar::new(),
            }
        }

        fn arrive(&self, timeout: Duration) -> bool {
            let mut count = self.arrived.lock().unwrap();
            *count += 1;
            self.all_here.notify_all();
            let (count, _) = self
                .all_here
                .wait_timeout_while(count, timeout, |c| *c < self.n)
                .unwrap();
            *count >= self.n
        }
    }

    fn pool() -> rayon::ThreadPool {
        rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap()
    }

    /// An input of `stage` already holding `value`: a stage the test does not run.
    fn ready<T>(stage: Stage, value: T) -> Input<T> {
        let (out, input) = port(stage);
        out.tx.send_replace(Some(Arc::new(Published {
            value: Mutex::new(Some(Arc::new(value))),
        })));
        input
    }

    /// Sets its flag when dropped.
    struct Flag<'a>(&'a std::sync::atomic::AtomicBool);

    impl Drop for Flag<'_> {
        fn drop(&mut self) {
            self.0.store(true, Ordering::SeqCst);
        }
    }

    #[test]
    fn a_value_is_dropped_when_its_last_reader_has_ended() {
        use std::sync::atomic::AtomicBool;
        let pool = pool();
        let dropped = AtomicBool::new(false);
        let seen = Mutex::new(vec![]);
        let note = |s: &'static str| {
            seen.lock()
                .unwrap()
                .push((s, dropped.load(Ordering::SeqCst)));
            Ok(())
        };
        // Serial, so the stages run in the order of STAGES: the kernel's readers are eigen,
        // dub and the two switched-off stages; segment runs between them, export after.
        run(&pool, true, |dag| {
            dag.block_on(async {
                let (i, n, w) = (
                    ready(Stage::Ingest, ()),
                    ready(Stage::Normals, ()),
                    ready(Stage::Sample, ()),
                );
                let (d, s) = (ready(Stage::Diffusion, ()), ready(Stage::Segment, ()));
                let (k_out, k) = port::<Flag<'_>>(Stage::Kernel);
                let (e_out, e) = port::<()>(Stage::Eigen);
                let (s_out, _) = port::<()>(Stage::Segment);
                let (b_out, _) = port::<()>(Stage::Dub);
                let (r_out, _) = port::<()>(Stage::Reconstruct);
                let (m_out, _) = port::<()>(Stage::Medialize);
                let (x_out, _) = port::<()>(Stage::Export);
                let all = (i.clone(), n.clone(), w.clone());
                tokio::join!(
                    dag.skip(Stage::Ingest),
                    dag.skip(Stage::Normals),
                    dag.skip(Stage::Sample),
                    dag.actor(Stage::Kernel, w.clone(), k_out, |_| Ok(Flag(&dropped))),
                    dag.actor(Stage::Eigen, k.clone(), e_out, |_| note("eigen")),
                    dag.skip(Stage::Diffusion),
                    dag.actor(
                        Stage::Segment,
                        (i.clone(), n.clone(), w.clone(), d.clone()),
                        s_out,
                        |_| note("segment")
                    ),
                    dag.actor(Stage::Dub, (w.clone(), k.clone()), b_out, |_| note("dub")),
                    dag.actor_if(
                        false,
                        Stage::Reconstruct,
                        (
                            i.clone(),
                            n.clone(),
                            w.clone(),
                            k.clone(),
                            d.clone(),
                            s.clone()
                        ),
                        r_out,
                        |_| Ok(())
                    ),
                    dag.actor_if(
                        false,
                        Stage::Medialize,
                        (all.0, all.1, all.2, k.clone(), e, d.clone()),
                        m_out,
                        |_| Ok(())
                    ),
                    dag.actor(Stage::Export, (i, n, w, d, s), x_out, |_| note("export")),
                );
                // Dropped already: nothing holds the port's value any more.
                assert!(k.peek().is_none());
            })
        })
        .unwrap();
        assert_eq!(
            *seen.lock().unwrap(),
            [
                ("eigen", false),
                ("segment", false),
                ("dub", false),
                ("export", true)
            ]
        );
    }

    #[test]
    fn a_value_stays_while_a_reader_has_not_ended() {
        // A graph that never runs one of the kernel's readers keeps the value.
        let pool = pool();
        run(&pool, false, |dag| {
            dag.block_on(async {
                let w = ready(Stage::Sample, ());
                let (k_out, k) = port::<u32>(Stage::Kernel);
                let (e_out, _) = port::<()>(Stage::Eigen);
                tokio::join!(
                    dag.actor(Stage::Kernel, w, k_out, |_| Ok(7)),
                    dag.actor(Stage::Eigen, k.clone(), e_out, |_| Ok(())),
                );
                assert_eq!(k.peek().as_deref(), Some(&7));
            })
        })
        .unwrap();
    }

    #[test]
    fn values_flow_along_the_edges() {
        let pool = pool();
        let seen = Mutex::new(None);
        run(&pool, false, |dag| {
            dag.block_on(async {
                let (a_out, a) = port::<u32>(Stage::Ingest);
                let (b_out, b) = port::<u32>(Stage::Normals);
                let (c_out, _) = port::<()>(Stage::Sample);
                tokio::join!(
                    dag.actor(Stage::Ingest, (), a_out, |()| Ok(20)),
                    dag.actor(Stage::Normals, a.clone(), b_out, |a| Ok(*a + 1)),
                    dag.actor(Stage::Sample, (a, b), c_out, |(a, b)| {
                        *seen.lock().unwrap() = Some(*a * 100 + *b);
                        Ok(())
                    }),
                );
            })
        })
        .unwrap();
        assert_eq!(*seen.lock().unwrap(), Some(2021));
    }

    /// An actor wired to read other stages than the registry's `reads` (or to publish on
    /// another stage's port) fails the run before it computes, naming the difference.
    #[test]
    fn wiring_that_disagrees_with_the_registry_is_an_error() {
        let pool = pool();
        for case in 0..3 {
            let ran = AtomicUsize::new(0);
            let err = run(&pool, false, |dag| {
                dag.block_on(async {
                    let i = ready(Stage::Ingest, ());
                    let n = ready(Stage::Normals, ());
                    let ran = &ran;
                    let work = move || {
                        ran.fetch_add(1, Ordering::SeqCst);
                        Ok(())
                    };
                    match case {
                        // Sample reads the cloud and the normals; here only the cloud.
                        0 => {
                            let (out, _) = port(Stage::Sample);
                            dag.actor(Stage::Sample, i, out, move |_| work()).await;
                        }
                        // The right inputs, another stage's port.
                        1 => {
                            let (out, _) = port(Stage::Kernel);
                            dag.actor(Stage::Sample, (i, n), out, move |_| work()).await;
                        }
                        // One input twice stands in for another.
                        _ => {
                            let (out, _) = port(Stage::Sample);
                            dag.actor(Stage::Sample, (i.clone(), i), out, move |_| work())
                                .await;
                        }
                    }
                })
            })
            .unwrap_err();
            let msg = err.to_string();
            assert!(msg.contains("sample") && msg.contains("registry"), "{msg}");
            assert!(msg.contains("reads [ingest, normals]"), "{msg}");
            assert_eq!(ran.load(Ordering::SeqCst), 0, "case {case} computed");
        }
    }

    /// A skipped optional stage's wiring is checked too, so a job that switches it off
    /// still proves it.
    #[test]
    fn a_skipped_stage_is_checked_as_well() {
        let pool = pool();
        let err = run(&pool, false, |dag| {
            dag.block_on(async {
                let (out, _) = port::<()>(Stage::Export);
                let w = ready(Stage::Sample, ());
                dag.actor_if(false, Stage::Export, w, out, |_| Ok(())).await;
            })
        })
        .unwrap_err();
        assert!(err.to_string().contains("export"), "{err}");
    }

    /// Two actors with the same input meet: each waits for the other, which can only
    /// arrive if the graph runs them at the same time (one after the other, the first gives
    /// up after the timeout and the test fails instead of hanging).
    #[test]
    fn independent_actors_run_at_the_same_time() {
        let pool = pool();
        let meeting = Meeting::new(2);
        let met = Mutex::new(vec![]);
        run(&pool, false, |dag| {
            dag.block_on(async {
                let w = ready(Stage::Sample, ());
                let (a_out, a) = port::<()>(Stage::Kernel);
                let (b_out, _) = port::<()>(Stage::Eigen);
                let (c_out, _) = port::<()>(Stage::Dub);
                tokio::join!(
                    dag.actor(Stage::Kernel, w.clone(), a_out, |_| Ok(())),
                    dag.actor(Stage::Eigen, a.clone(), b_out, |_| {
                        let on_time = meeting.arrive(Duration::from_secs(60));
                        met.lock().unwrap().push(on_time);
                        Ok(())
                    }),
                    dag.actor(Stage::Dub, (w, a), c_out, |_| {
                        let on_time = meeting.arrive(Duration::from_secs(60));
                        met.lock().unwrap().push(on_time);
                        Ok(())
                    }),
                );
            })
        })
        .unwrap();
        assert_eq!(
            *met.lock().unwrap(),
            [true, true],
            "the two actors never met"
        );
    }

    #[test]
    fn a_serial_graph_runs_in_stage_order() {
        let pool = pool();
        let order = Mutex::new(vec![]);
        let log = |s: &'static str| {
            order.lock().unwrap().push(s);
            Ok(())
        };
        run(&pool, true, |dag| {
            dag.block_on(async {
                let w = ready(Stage::Sample, ());
                let (a_out, a) = port::<()>(Stage::Kernel);
                let (b_out, _) = port::<()>(Stage::Eigen);
                let (c_out, _) = port::<()>(Stage::Dub);
                // Declared out of order, both ready at once: the serial graph still runs dub
                // after eigen, as STAGES lists them.
                tokio::join!(
                    dag.actor(Stage::Dub, (w.clone(), a.clone()), c_out, move |_| log(
                        "dub"
                    )),
                    dag.actor(Stage::Eigen, a, b_out, move |_| log("eigen")),
                    dag.actor(Stage::Kernel, w, a_out, move |_| log("kernel")),
                    dag.skip(Stage::Ingest),
                    dag.skip(Stage::Normals),
                    dag.skip(Stage::Sample),
                    dag.skip(Stage::Diffusion),
                    dag.skip(Stage::Segment),
                );
            })
        })
        .unwrap();
        assert_eq!(*order.lock().unwrap(), ["kernel", "eigen", "dub"]);
    }

    #[test]
    fn a_failure_stops_what_depends_on_it_and_is_the_outcome() {
        let pool = pool();
        let ran = AtomicUsize::new(0);
        let err = run(&pool, false, |dag| {
            dag.block_on(async {
                let (n, w) = (ready(Stage::Normals, ()), ready(Stage::Sample, ()));
                let (a_out, a) = port::<()>(Stage::Kernel);
                let (b_out, b) = port::<()>(Stage::Eigen);
                let (c_out, _) = port::<()>(Stage::Diffusion);
                tokio::join!(
                    dag.actor(Stage::Kernel, w.clone(), a_out, |_| {
                        Err(Error::config("kernel.kind", "broken"))
                    }),
                    dag.actor(Stage::Eigen, a, b_out, |_| {
                        ran.fetch_add(1, Ordering::SeqCst);
                        Ok(())
                    }),
                    dag.actor(Stage::Diffusion, (n, w, b), c_out, |_| {
                        ran.fetch_add(1, Ordering::SeqCst);
                        Ok(())
                    }),
                );
            })
        })
        .unwrap_err();
        assert!(err.to_string().contains("kernel.kind"), "{err}");
        assert_eq!(ran.load(Ordering::SeqCst), 0);
    }
}

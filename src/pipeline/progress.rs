//! Progress of the running stages: a bar per running stage on a terminal
//! (indicatif, with counts, rate and ETA), plain periodic log lines elsewhere (at most one
//! every [`LOG_INTERVAL`]), nothing with `--quiet`, and with `--progress FILE`
//! machine-readable JSON lines:
//!
//! ```text
//! {"event":"start","stage":"kernel","elapsed_s":0.0}
//! {"event":"progress","stage":"kernel","done":512,"total":1200,"unit":"rows","elapsed_s":0.4}
//! {"event":"finish","stage":"kernel","done":1200,"total":1200,"unit":"rows","elapsed_s":0.9,"reused":false}
//! ```
//!
//! `elapsed_s` counts from the stage's start; `total` is `null` while unknown; `done` never
//! decreases. A stage that fails ends with a `"fail"` event instead of `"finish"`.
//!
//! Counting is one relaxed atomic add ([`StageProgress::inc`], called from rayon workers);
//! a ticker thread reads the counters and draws, so reporting costs the stages nothing and
//! cannot change their results. The runner registers each stage and makes its handle the
//! thread's [`current`] one while the stage runs: stage code fetches it once with
//! [`current`] on the thread that runs the stage and clones it into parallel closures.

use std::cell::RefCell;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, Instant};

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

use crate::error::{IoContext, Result};

/// How progress is shown on stderr.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Display {
    /// indicatif bars (stderr is a terminal).
    Bars,
    /// Plain log lines, at most one every [`LOG_INTERVAL`] (CI, redirected stderr).
    Log,
    /// Nothing (`--quiet`).
    Silent,
}

/// Shortest time between two progress log lines in [`Display::Log`].
pub const LOG_INTERVAL: Duration = Duration::from_secs(5);
/// Shortest time between two `"progress"` lines of one stage in the JSON file.
const JSON_INTERVAL: Duration = Duration::from_millis(250);
/// How often the ticker thread looks at the counters.
const TICK: Duration = Duration::from_millis(100);
/// `total` while it is unknown.
const UNKNOWN: u64 = u64::MAX;

/// The run's progress reporter. Cheap to clone; the default reports nothing.
#[derive(Clone, Default)]
pub struct Progress {
    inner: Option<Arc<Inner>>,
}

impl std::fmt::Debug for Progress {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.inner {
            None => f.write_str("Progress(off)"),
            Some(i) => write!(f, "Progress({:?}, json: {})", i.display, i.json.is_some()),
        }
    }
}

struct Inner {
    display: Display,
    json: Option<Mutex<std::fs::File>>,
    bars: Option<MultiProgress>,
    /// Registered stages; the ticker and the stage events lock it, which keeps every stage's
    /// JSON lines in order (no progress line after its finish line).
    stages: Mutex<Vec<Tracked>>,
    last_log: Mutex<Option<Instant>>,
}

struct Tracked {
    shared: Arc<Shared>,
    bar: Option<ProgressBar>,
    last_json: Option<(Instant, u64)>,
}

struct Shared {
    name: String,
    start: Instant,
    done: AtomicU64,
    total: AtomicU64,
    unit: Mutex<&'static str>,
    finished: AtomicBool,
    owner: Weak<Inner>,
}

/// One running stage's counter. Cheap to clone and `Send + Sync`; the default counts into
/// nothing.
#[derive(Clone, Default)]
pub struct StageProgress {
    shared: Option<Arc<Shared>>,
}

/// Bars currently drawn, so that log lines can be printed above them.
static BARS: Mutex<Option<MultiProgress>> = Mutex::new(None);

thread_local! {
    static CURRENT: RefCell<StageProgress> = RefCell::new(StageProgress::default());
}

/// The handle of the stage running on this thread (a no-op handle outside a stage).
pub fn current() -> StageProgress {
    CURRENT.with(|c| c.borrow().clone())
}

/// Makes a stage's handle the thread's [`current`] one until dropped.
pub struct CurrentGuard {
    previous: StageProgress,
}

impl Drop for CurrentGuard {
    fn drop(&mut self) {
        let prev = std::mem::take(&mut self.previous);
        CURRENT.with(|c| *c.borrow_mut() = prev);
    }
}

impl Progress {
    /// A reporter showing progress as `display` says and, with `json`, writing JSON lines to
    /// that file (created or truncated).
    ///
    /// # Errors
    /// [`crate::Error::Io`] creating the file.
    pub fn new(display: Display, json: Option<&Path>) -> Result<Progress> {
        if display == Display::Silent && json.is_none() {
            return Ok(Progress::default());
        }
        let json = match json {
            Some(p) => Some(Mutex::new(std::fs::File::create(p).at(p)?)),
            None => None,
        };
        let bars = (display == Display::Bars).then(MultiProgress::new);
        *BARS.lock().expect("bars lock") = bars.clone();
        let inner = Arc::new(Inner {
            display,
            json,
            bars,
            stages: Mutex::new(vec![]),
            last_log: Mutex::new(None),
        });
        let weak = Arc::downgrade(&inner);
        std::thread::Builder::new()
            .name("progress".into())
            .spawn(move || ticker(weak))
            .map_err(|e| crate::Error::io(PathBuf::from("<progress thread>"), e))?;
        Ok(Progress { inner: Some(inner) })
    }

    /// Start reporting stage `name`: a `"start"` event, a bar. Its total is unknown until
    /// [`StageProgress::set_total`].
    pub fn stage(&self, name: &str) -> StageProgress {
        let Some(inner) = &self.inner else {
            return StageProgress::default();
        };
        let shared = Arc::new(Shared {
            name: name.to_string(),
            start: Instant::now(),
            done: AtomicU64::new(0),
            total: AtomicU64::new(UNKNOWN),
            unit: Mutex::new(""),
            finished: AtomicBool::new(false),
            owner: Arc::downgrade(inner),
        });
        let bar = inner.bars.as_ref().map(|m| {
            let b = m.add(ProgressBar::new_spinner().with_prefix(name.to_string()));
            b.set_style(style(false));
            b
        });
        let mut stages = inner.stages.lock().expect("progress lock");
        inner.write_json(&serde_json::json!({
            "event": "start", "stage": name, "elapsed_s": 0.0,
        }));
        stages.push(Tracked {
            shared: shared.clone(),
            bar,
            last_json: None,
        });
        StageProgress {
            shared: Some(shared),
        }
    }
}

impl Inner {
    fn write_json(&self, v: &serde_json::Value) {
        if let Some(f) = &self.json {
            let mut line = v.to_string();
            line.push('\n');
            // Progress is advisory: a full disk must not fail the run.
            let _ = f.lock().expect("json lock").write_all(line.as_bytes());
        }
    }
}

fn style(known_total: bool) -> ProgressStyle {
    let t = if known_total {
        "{prefix:>11} [{bar:30}] {human_pos}/{human_len} {msg}, ETA {eta}"
    } else {
        "{prefix:>11} {spinner} {human_pos} {msg}, {elapsed}"
    };
    ProgressStyle::with_template(t)
        .expect("valid template")
        .progress_chars("=> ")
}

impl StageProgress {
    /// Set (or change) the amount of work and its unit (`"points"`, `"rows"`, …).
    pub fn set_total(&self, total: u64, unit: &'static str) {
        if let Some(s) = &self.shared {
            s.total.store(total, Ordering::Relaxed);
            *s.unit.lock().expect("unit lock") = unit;
        }
    }

    /// Name the unit of work while its amount is unknown (`"passes"`).
    pub fn set_unit(&self, unit: &'static str) {
        if let Some(s) = &self.shared {
            *s.unit.lock().expect("unit lock") = unit;
        }
    }

    /// Count `n` more units done. Cheap; callable from any thread.
    pub fn inc(&self, n: u64) {
        if let Some(s) = &self.shared {
            s.done.fetch_add(n, Ordering::Relaxed);
        }
    }

    /// Units counted so far.
    pub fn done(&self) -> u64 {
        self.shared
            .as_ref()
            .map_or(0, |s| s.done.load(Ordering::Relaxed))
    }

    /// Make this the thread's [`current`] handle until the guard is dropped.
    pub fn enter(&self) -> CurrentGuard {
        let previous = CURRENT.with(|c| std::mem::replace(&mut *c.borrow_mut(), self.clone()));
        CurrentGuard { previous }
    }

    /// The stage finished (computed): a `"finish"` event; its bar goes away.
    pub fn finish(&self) {
        self.end("finish", Some(false));
    }

    /// The stage's outputs were reused from an earlier run: a `"finish"` event with
    /// `"reused": true`.
    pub fn finish_reused(&self) {
        self.end("finish", Some(true));
    }

    /// The stage failed: a `"fail"` event.
    pub fn fail(&self) {
        self.end("fail", None);
    }

    fn end(&self, event: &str, reused: Option<bool>) {
        let Some(s) = &self.shared else { return };
        let Some(inner) = s.owner.upgrade() else {
            return;
        };
        let mut stages = inner.stages.lock().expect("progress lock");
        if s.finished.swap(true, Ordering::Relaxed) {
            return;
        }
        let mut v = s.snapshot(event);
        if let Some(r) = reused {
            v["reused"] = r.into();
        }
        inner.write_json(&v);
        if let Some(pos) = stages.iter().position(|t| Arc::ptr_eq(&t.shared, s)) {
            let t = stages.remove(pos);
            if let Some(b) = t.bar {
                b.finish_and_clear();
            }
        }
    }
}

impl Shared {
    fn total(&self) -> Option<u64> {
        let t = self.total.load(Ordering::Relaxed);
        (t != UNKNOWN).then_some(t)
    }

    fn snapshot(&self, event: &str) -> serde_json::Value {
        serde_json::json!({
            "event": event,
            "stage": self.name,
            "done": self.done.load(Ordering::Relaxed),
            "total": self.total(),
            "unit": *self.unit.lock().expect("unit lock"),
            "elapsed_s": self.start.elapsed().as_secs_f64(),
        })
    }

    /// `rows, 530/s`: the unit and the mean rate since the start.
    fn rate(&self) -> String {
        let done = self.done.load(Ordering::Relaxed);
        let unit = *self.unit.lock().expect("unit lock");
        let rate = done as f64 / self.start.elapsed().as_secs_f64().max(1e-9);
        format!("{unit} {}/s", human(rate))
    }

    /// `kernel: 512/1200 rows (43%), 1.2k rows/s, ETA 1 s`
    fn log_line(&self) -> String {
        let done = self.done.load(Ordering::Relaxed);
        let unit = *self.unit.lock().expect("unit lock");
        let secs = self.start.elapsed().as_secs_f64().max(1e-9);
        let rate = done as f64 / secs;
        match self.total() {
            Some(t) if t > 0 => {
                let eta = if rate > 0.0 {
                    format!(", ETA {:.0} s", t.saturating_sub(done) as f64 / rate)
                } else {
                    String::new()
                };
                format!(
                    "{}: {done}/{t} {unit} ({:.0}%), {} {unit}/s{eta}",
                    self.name,
                    100.0 * done as f64 / t as f64,
                    human(rate)
                )
            }
            _ => format!("{}: {done} {unit}, {} {unit}/s", self.name, human(rate)),
        }
    }
}

/// A rate with three significant digits: `0.52`, `12.3`, `530`, `12.3k`, `1.20M`.
fn human(x: f64) -> String {
    let (v, suffix) = if x >= 1e6 {
        (x / 1e6, "M")
    } else if x >= 1e3 {
        (x / 1e3, "k")
    } else {
        (x, "")
    };
    let digits = if v >= 100.0 {
        0
    } else if v >= 10.0 {
        1
    } else {
        2
    };
    format!("{v:.digits$}{suffix}")
}

fn ticker(weak: Weak<Inner>) {
    loop {
        std::thread::sleep(TICK);
        let Some(inner) = weak.upgrade() else { return };
        tick(&inner);
    }
}

fn tick(inner: &Inner) {
    let now = Instant::now();
    let mut stages = inner.stages.lock().expect("progress lock");
    let mut lines = vec![];
    for t in stages.iter_mut() {
        let s = &t.shared;
        let done = s.done.load(Ordering::Relaxed);
        if let Some(b) = &t.bar {
            match s.total() {
                Some(total) if b.length() != Some(total) => {
                    b.set_style(style(true));
                    b.set_length(total);
                }
                _ => {}
            }
            b.set_message(s.rate());
            b.set_position(done);
        }
        let due = t
            .last_json
            .is_none_or(|(at, d)| d != done && now - at >= JSON_INTERVAL);
        if inner.json.is_some() && due && done > 0 {
            inner.write_json(&s.snapshot("progress"));
            t.last_json = Some((now, done));
        }
        if inner.display == Display::Log && now - s.start >= LOG_INTERVAL {
            lines.push(s.log_line());
        }
    }
    drop(stages);
    if !lines.is_empty() {
        let mut last = inner.last_log.lock().expect("log lock");
        if last.is_none_or(|at| now - at >= LOG_INTERVAL) {
            *last = Some(now);
            tracing::info!("{}", lines.join("; "));
        }
    }
}

/// A writer for log lines (`tracing_subscriber`'s `with_writer(progress::stderr)`): plain
/// stderr, but printed above the bars while bars are drawn.
pub fn stderr() -> StderrWriter {
    StderrWriter
}

/// See [`stderr`].
#[derive(Debug, Clone, Copy)]
pub struct StderrWriter;

impl Write for StderrWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let bars = BARS.lock().map(|b| b.clone()).unwrap_or(None);
        match bars {
            Some(m) => m.suspend(|| std::io::stderr().write_all(buf))?,
            None => std::io::stderr().write_all(buf)?,
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn events(path: &Path) -> Vec<serde_json::Value> {
        std::fs::read_to_string(path)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    }

    #[test]
    fn counts_from_many_threads_and_writes_ordered_events() {
        use rayon::prelude::*;
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("p.jsonl");
        let p = Progress::new(Display::Silent, Some(&file)).unwrap();
        let s = p.stage("normals");
        s.set_total(10_000, "points");
        {
            let _g = s.enter();
            let cur = current();
            (0..10_000).into_par_iter().for_each(|_| cur.inc(1));
        }
        assert_eq!(s.done(), 10_000);
        assert_eq!(current().done(), 0, "the guard restores the no-op handle");
        s.finish();
        s.finish();
        let ev = events(&file);
        assert_eq!(ev.first().unwrap()["event"], "start");
        let last = ev.last().unwrap();
        assert_eq!(last["event"], "finish");
        assert_eq!(last["done"], 10_000);
        assert_eq!(last["total"], 10_000);
        assert_eq!(last["reused"], false);
        assert_eq!(ev.iter().filter(|e| e["event"] == "finish").count(), 1);
    }

    #[test]
    fn the_default_reporter_does_nothing() {
        let s = Progress::default().stage("kernel");
        s.inc(5);
        s.finish();
        assert_eq!(s.done(), 0);
    }
}

//! Progress of long stages: a bar in a terminal; in a batch job's log (stderr not a terminal)
//! a plain line at a steady pace instead, so the log shows where a job is.

use indicatif::{ProgressBar, ProgressStyle};
use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The least time between two plain lines (the last unit always prints one).
const HEADLESS_INTERVAL: Duration = Duration::from_secs(30);

/// A progress display of one stage over `len` units (epochs or tasks).
pub struct StageBar {
    stage: String,
    display: Display,
}

enum Display {
    Bar(ProgressBar),
    Lines(Mutex<Lines>),
}

/// The state of the plain-line display.
struct Lines {
    len: u64,
    pos: u64,
    /// Position and time when this invocation started (a resumed stage starts late).
    first: u64,
    started: Instant,
    last_line: Option<Instant>,
    message: String,
}

/// `h:mm:ss` of a duration in seconds.
pub fn clock(seconds: f64) -> String {
    let s = seconds.max(0.0).round() as u64;
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

impl StageBar {
    /// A display over `len` units labelled `stage`: a bar when stderr is a terminal, plain
    /// lines otherwise.
    pub fn new(stage: &str, len: u64) -> Self {
        Self::with_mode(stage, len, std::io::stderr().is_terminal())
    }

    /// [`StageBar::new`] with the display chosen by `terminal`.
    pub fn with_mode(stage: &str, len: u64, terminal: bool) -> Self {
        let display = if terminal {
            let bar = ProgressBar::new(len);
            bar.set_style(
                ProgressStyle::with_template(&format!(
                    "{stage:>16} [{{bar:30}}] {{pos}}/{{len}} {{elapsed_precise}} eta {{eta}} {{msg}}"
                ))
                .expect("a valid template")
                .progress_chars("=> "),
            );
            Display::Bar(bar)
        } else {
            Display::Lines(Mutex::new(Lines {
                len,
                pos: 0,
                first: 0,
                started: Instant::now(),
                last_line: None,
                message: String::new(),
            }))
        };
        StageBar {
            stage: stage.to_string(),
            display,
        }
    }

    fn lines(&self, f: impl FnOnce(&mut Lines)) {
        if let Display::Lines(lines) = &self.display {
            f(&mut lines.lock().unwrap_or_else(|e| e.into_inner()));
        }
    }

    /// Sets the number of units (known only once a stage has started).
    pub fn set_length(&self, len: u64) {
        match &self.display {
            Display::Bar(bar) => bar.set_length(len),
            Display::Lines(_) => self.lines(|l| l.len = len),
        }
    }

    /// Jumps to `pos` (a resumed stage) without printing.
    pub fn set_position(&self, pos: u64) {
        match &self.display {
            Display::Bar(bar) => bar.set_position(pos),
            Display::Lines(_) => self.lines(|l| {
                l.pos = pos;
                l.first = pos;
                l.started = Instant::now();
            }),
        }
    }

    /// The latest figures, shown after the bar (and in the next plain line): set them before
    /// [`StageBar::inc`].
    pub fn message(&self, text: &str) {
        match &self.display {
            Display::Bar(bar) => bar.set_message(text.to_string()),
            Display::Lines(_) => self.lines(|l| l.message = text.to_string()),
        }
    }

    /// One unit done.
    pub fn inc(&self) {
        match &self.display {
            Display::Bar(bar) => bar.inc(1),
            Display::Lines(_) => self.lines(|l| {
                l.pos += 1;
                let now = Instant::now();
                let due = l
                    .last_line
                    .is_none_or(|t| now.duration_since(t) >= HEADLESS_INTERVAL);
                if due || l.pos >= l.len {
                    l.last_line = Some(now);
                    crate::errln!("{}", headless_line(&self.stage, l, now));
                }
            }),
        }
    }

    /// Leaves the finished bar on screen (plain lines: nothing more to print).
    pub fn finish(&self) {
        if let Display::Bar(bar) = &self.display {
            bar.finish();
        }
    }

    /// Removes the bar (plain lines: nothing to remove).
    pub fn finish_and_clear(&self) {
        if let Display::Bar(bar) = &self.display {
            bar.finish_and_clear();
        }
    }
}

/// `stage: pos/len, elapsed, s per unit, eta, message`.
fn headless_line(stage: &str, l: &Lines, now: Instant) -> String {
    let elapsed = now.duration_since(l.started).as_secs_f64();
    let done = l.pos.saturating_sub(l.first).max(1) as f64;
    let per_unit = elapsed / done;
    let eta = per_unit * l.len.saturating_sub(l.pos) as f64;
    format!(
        "{stage}: {}/{} elapsed {} ({per_unit:.1} s each) eta {} {}",
        l.pos,
        l.len,
        clock(elapsed),
        clock(eta),
        l.message
    )
    .trim_end()
    .to_string()
}

/// One CSV row built as (column, value) pairs: a file's header and its rows come from the
/// same list, so they cannot drift apart.
#[derive(Debug, Clone, Default)]
pub struct CsvRow {
    names: Vec<String>,
    values: Vec<String>,
}

impl CsvRow {
    /// An empty row.
    pub fn new() -> Self {
        Self::default()
    }

    /// The row with one more column: its name and its value as `Display` writes it.
    pub fn cell(mut self, name: impl Into<String>, value: impl std::fmt::Display) -> Self {
        self.names.push(name.into());
        self.values.push(value.to_string());
        self
    }

    /// The header line: the column names, comma-separated.
    pub fn header(&self) -> String {
        self.names.join(",")
    }

    /// The row's line: the values, comma-separated.
    pub fn line(&self) -> String {
        self.values.join(",")
    }
}

/// The rows of a per-epoch CSV's text (header skipped) whose first column is an epoch <=
/// `epoch`, each with its newline: what a stage resumed after that epoch keeps of its curve.
pub fn rows_through_epoch(csv: &str, epoch: u64) -> String {
    let mut kept = String::new();
    for line in csv.lines().skip(1) {
        let row_epoch: Option<u64> = line.split(',').next().and_then(|f| f.parse().ok());
        if row_epoch.is_some_and(|e| e <= epoch) {
            kept.push_str(line);
            kept.push('\n');
        }
    }
    kept
}

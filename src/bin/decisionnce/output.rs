//! Standard output that reports its failures instead of panicking.
//!
//! `println!` panics when stdout is a closed pipe (`decisionnce ... | head -1`) or a full device
//! (`> /dev/full`). Commands print through [`outln!`] instead, which returns an error naming
//! standard output; `main` ends quietly with success on a broken pipe, as Unix tools do, and
//! reports any other write failure with exit status 1.

use decisionnce::Error;
use std::io::Write;

/// The `path` of errors from writing standard output.
pub const STDOUT: &str = "standard output";

/// Whether a status line is on the terminal (see [`status`]).
static STATUS_SHOWN: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// Shows `message` as a status line on stderr when it is a terminal (what a long, silent phase is
/// doing: compiling pipelines, warming up); the next line written to standard output clears it.
/// Nothing in a log.
pub fn status(message: &str) {
    use std::io::IsTerminal;
    if std::io::stderr().is_terminal() {
        let _ = write!(std::io::stderr(), "\r\x1b[2K{message}");
        STATUS_SHOWN.store(true, std::sync::atomic::Ordering::Relaxed);
    }
}

fn clear_status() {
    if STATUS_SHOWN.swap(false, std::sync::atomic::Ordering::Relaxed) {
        let _ = write!(std::io::stderr(), "\r\x1b[2K");
    }
}

/// Writes one formatted line to standard output.
pub fn write_line(args: std::fmt::Arguments) -> decisionnce::Result<()> {
    clear_status();
    let mut out = std::io::stdout().lock();
    out.write_fmt(args).and_then(|()| out.write_all(b"\n")).map_err(stdout_error)
}

/// Writes formatted text (no newline added) to standard output and flushes it.
pub fn write_text(args: std::fmt::Arguments) -> decisionnce::Result<()> {
    let mut out = std::io::stdout().lock();
    out.write_fmt(args).and_then(|()| out.flush()).map_err(stdout_error)
}

/// Flushes whatever standard output still buffers (called once before exit).
pub fn flush() -> decisionnce::Result<()> {
    std::io::stdout().lock().flush().map_err(stdout_error)
}

fn stdout_error(source: std::io::Error) -> Error {
    Error::Io { path: STDOUT.into(), source }
}

/// True for the error of writing to a pipe whose reader has gone.
pub fn is_broken_pipe(e: &Error) -> bool {
    matches!(e, Error::Io { path, source } if path == STDOUT && source.kind() == std::io::ErrorKind::BrokenPipe)
}

/// `println!` that returns `Result<()>` instead of panicking.
macro_rules! outln {
    () => { $crate::output::write_line(format_args!("")) };
    ($($arg:tt)*) => { $crate::output::write_line(format_args!($($arg)*)) };
}

/// `print!` that returns `Result<()>` instead of panicking.
macro_rules! out {
    ($($arg:tt)*) => { $crate::output::write_text(format_args!($($arg)*)) };
}

/// Progress of a long command on stderr: a bar (indicatif) on a terminal; in a log (stderr not a
/// terminal) a plain line every tenth of the work, so logs hold no `\r` or escape sequences.
pub struct Progress {
    label: String,
    total: usize,
    bar: Option<indicatif::ProgressBar>,
    shown: usize,
    every: usize,
    message: String,
    started: std::time::Instant,
    /// Items already done when the work (re)started, left out of the rate.
    base: usize,
}

impl Progress {
    pub fn new(label: impl Into<String>, total: usize) -> Self {
        use std::io::IsTerminal;
        let label = label.into();
        let bar = std::io::stderr().is_terminal().then(|| {
            let style = indicatif::ProgressStyle::with_template(
                "{prefix}: {bar:30} {pos}/{len}  {per_sec}  ETA {eta}  {msg}",
            )
            .expect("the template is valid");
            indicatif::ProgressBar::new(total as u64).with_style(style).with_prefix(label.clone())
        });
        Progress {
            label,
            total,
            bar,
            shown: 0,
            every: total.div_ceil(10).max(1),
            message: String::new(),
            started: std::time::Instant::now(),
            base: 0,
        }
    }

    /// In a log, a line every `n` items (default: every tenth of the work), besides the first
    /// and the last.
    pub fn log_every(mut self, n: usize) -> Self {
        self.every = n.max(1);
        self
    }

    /// The work continues from `done` items (a resumed run): the rate counts only what follows.
    pub fn starting_at(mut self, done: usize) -> Self {
        self.base = done;
        self.shown = done;
        if let Some(bar) = &self.bar {
            bar.set_position(done as u64);
            bar.reset_eta();
        }
        self
    }

    /// Text shown after the counts (a loss, a rate).
    pub fn set_message(&mut self, message: impl Into<String>) {
        self.message = message.into();
        if let Some(bar) = &self.bar {
            bar.set_message(self.message.clone());
        }
    }

    /// `done` of `total` items are finished.
    pub fn set(&mut self, done: usize) {
        if let Some(bar) = &self.bar {
            bar.set_position(done as u64);
            return;
        }
        if done == self.base + 1 || done == self.total || done >= self.shown + self.every {
            self.shown = done;
            // The bar's rate and ETA, written out.
            let rate = done.saturating_sub(self.base) as f64 / self.started.elapsed().as_secs_f64().max(1e-9);
            let left = self.total.saturating_sub(done) as f64 / rate.max(1e-9);
            let sep = if self.message.is_empty() { "" } else { "  " };
            // Progress is a courtesy: a closed stderr must not stop the work.
            let _ = writeln!(
                std::io::stderr(),
                "{}: {done}/{}  {rate:.2}/s  ETA {}{sep}{}",
                self.label,
                self.total,
                duration(left),
                self.message
            );
        }
    }

    /// Runs `f` (which prints) with the bar cleared from the terminal, then draws it again.
    pub fn suspend<R>(&self, f: impl FnOnce() -> R) -> R {
        match &self.bar {
            Some(bar) => bar.suspend(f),
            None => f(),
        }
    }

    /// Leaves the finished bar on the terminal.
    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish();
        }
    }
}

/// `seconds` as 1h02m or 3m05s.
fn duration(seconds: f64) -> String {
    let s = seconds.max(0.0) as u64;
    if s >= 3600 { format!("{}h{:02}m", s / 3600, s / 60 % 60) } else { format!("{}m{:02}s", s / 60, s % 60) }
}

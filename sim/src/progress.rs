//! Progress bars for long jobs, one style everywhere.
//!
//! On a terminal the bar redraws in place. When stderr is a file or a pipe (training in the
//! background with its output in a log) indicatif would draw nothing at all, so the bar is
//! written there as a plain line every [`LOG_EVERY`] instead, and a log shows how far a
//! 30-minute job has got.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle, TermLike};
use std::io::{IsTerminal, Write};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// How often a bar is written to a non-terminal stderr.
pub const LOG_EVERY: Duration = Duration::from_secs(30);

pub fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    if !std::io::stderr().is_terminal() {
        pb.set_draw_target(ProgressDrawTarget::term_like(Box::new(LogLines::new(LOG_EVERY))));
    }
    let style = ProgressStyle::with_template(
        "{msg:>12} [{elapsed_precise}] {bar:40.cyan/blue} {pos}/{len} ({per_sec}, eta {eta})",
    )
    .unwrap_or_else(|_| ProgressStyle::default_bar());
    pb.set_style(style.progress_chars("=> "));
    pb.set_message(what.to_string());
    pb
}

/// A "terminal" that is a log: cursor moves are ignored and a drawn line is kept only if
/// `every` has passed since the last one kept.
#[derive(Debug)]
struct LogLines {
    every: Duration,
    last: Mutex<Option<Instant>>,
}

impl LogLines {
    fn new(every: Duration) -> Self {
        LogLines { every, last: Mutex::new(None) }
    }

    /// Whether a line drawn now is written (and, if so, now becomes the last write).
    fn due(&self) -> bool {
        let Ok(mut last) = self.last.lock() else { return false };
        let now = Instant::now();
        match *last {
            Some(t) if now.duration_since(t) < self.every => false,
            _ => {
                *last = Some(now);
                true
            }
        }
    }
}

impl TermLike for LogLines {
    fn width(&self) -> u16 {
        120
    }
    fn move_cursor_up(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_down(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_right(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn move_cursor_left(&self, _: usize) -> std::io::Result<()> {
        Ok(())
    }
    fn write_line(&self, s: &str) -> std::io::Result<()> {
        self.write_str(s)
    }
    fn write_str(&self, s: &str) -> std::io::Result<()> {
        if s.trim().is_empty() || !self.due() {
            return Ok(());
        }
        writeln!(std::io::stderr(), "{s}")
    }
    fn clear_line(&self) -> std::io::Result<()> {
        Ok(())
    }
    fn flush(&self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_log_keeps_one_line_per_interval() {
        let log = LogLines::new(Duration::from_millis(200));
        assert!(log.due(), "the first line is written");
        assert!(!log.due(), "a redraw right after is dropped");
        std::thread::sleep(Duration::from_millis(250));
        assert!(log.due(), "the next one after the interval is written");
    }
}

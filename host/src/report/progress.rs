//! Progress of long CLI jobs (calibration, trials, hand-eye collection):
//! an indicatif bar on stderr when stdout is a terminal and `--json` is not
//! given, else nothing at all, so scripts and pipes see only their output.

use std::io::IsTerminal;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressStyle};

/// A bar, or nothing when it must stay quiet.
pub struct Progress(Option<ProgressBar>);

/// Whether a job should show progress: stdout a terminal, no `--json`.
pub fn wanted(json: bool) -> bool {
    !json && std::io::stdout().is_terminal() && std::io::stderr().is_terminal()
}

impl Progress {
    /// A bar of `len` steps labelled `what`.
    pub fn bar(len: u64, what: &str, json: bool) -> Self {
        if !wanted(json) {
            return Self(None);
        }
        let b = ProgressBar::new(len);
        b.set_style(
            ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} {elapsed}")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        b.set_message(what.to_string());
        Self(Some(b))
    }

    /// A spinner for a job of unknown length.
    pub fn spinner(what: &str, json: bool) -> Self {
        if !wanted(json) {
            return Self(None);
        }
        let b = ProgressBar::new_spinner();
        b.set_message(what.to_string());
        b.enable_steady_tick(Duration::from_millis(120));
        Self(Some(b))
    }

    /// Quiet (no terminal).
    pub fn hidden() -> Self {
        Self(None)
    }

    pub fn is_shown(&self) -> bool {
        self.0.is_some()
    }

    pub fn inc(&self) {
        if let Some(b) = &self.0 {
            b.inc(1);
        }
    }

    /// A line printed above the bar (or to stderr when there is none).
    pub fn println(&self, line: &str) {
        match &self.0 {
            Some(b) => b.println(line),
            None => eprintln!("{line}"),
        }
    }

    pub fn finish(&self) {
        if let Some(b) = &self.0 {
            b.finish_and_clear();
        }
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        self.finish();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_is_always_quiet() {
        assert!(!wanted(true));
        assert!(!Progress::bar(10, "x", true).is_shown());
        assert!(!Progress::spinner("x", true).is_shown());
    }
}

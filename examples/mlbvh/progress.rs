//! The progress line on stderr.

use mlbvh::Progress;
use std::cell::Cell;
use std::io::IsTerminal;
use std::time::Instant;

/// A one-line progress display on stderr, only when it is a terminal.
pub struct Bar {
    on: bool,
    last: Cell<Option<Instant>>,
}

impl Bar {
    pub fn new() -> Bar {
        Bar { on: std::io::stderr().is_terminal(), last: Cell::new(None) }
    }
    pub fn clear(&self) {
        if self.on && self.last.get().is_some() {
            eprint!("\r{:60}\r", "");
        }
    }
}

impl Progress for Bar {
    fn update(&self, stage: &'static str, done: u64, total: u64) {
        if !self.on || self.last.get().is_some_and(|t| t.elapsed().as_millis() < 100 && done < total) {
            return;
        }
        self.last.set(Some(Instant::now()));
        let pct = if total == 0 { 100.0 } else { 100.0 * done as f64 / total as f64 };
        eprint!("\r{stage:>9} {pct:5.1}% ({done}/{total})    ");
    }
}

/// Progress over several trace calls: each call's rays counted on from
/// the ones before, out of the whole.
pub struct Overall<'a> {
    bar: &'a Bar,
    before: Cell<u64>,
    total: Cell<u64>,
}

impl<'a> Overall<'a> {
    /// `total` rays to come, none done.
    pub fn new(bar: &'a Bar, total: u64) -> Overall<'a> {
        Overall { bar, before: Cell::new(0), total: Cell::new(total) }
    }
    /// A trace call of `rays` rays is done.
    pub fn advance(&self, rays: u64) {
        self.before.set(self.before.get() + rays);
    }
    /// Counts again from none, out of a new `total` (render's AO rays).
    pub fn restart(&self, total: u64) {
        self.before.set(0);
        self.total.set(total);
    }
}

impl Progress for Overall<'_> {
    fn update(&self, stage: &'static str, done: u64, _total: u64) {
        let done = self.before.get() + done;
        self.bar.update(stage, done, self.total.get().max(done));
    }
}

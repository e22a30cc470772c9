//! The progress line on stderr.

use mlbvh::Progress;
use std::cell::Cell;
use std::io::IsTerminal;
use std::time::Instant;

/// A one-line progress display on stderr, only when it is a terminal and
/// no `--json` report was asked for: each stage's share done, its rate
/// since the stage began, and the time left at that rate.
pub struct Bar {
    on: bool,
    last: Cell<Option<Instant>>,
    /// The stage shown, when it began, and what was done then.
    stage: Cell<Option<(&'static str, Instant, u64)>>,
}

impl Bar {
    /// A bar, quiet under `--json` (`json`) or off a terminal.
    pub fn new(json: bool) -> Bar {
        Bar { on: !json && std::io::stderr().is_terminal(), last: Cell::new(None), stage: Cell::new(None) }
    }
    pub fn clear(&self) {
        if self.on && self.last.get().is_some() {
            eprint!("\r{:78}\r", "");
        }
    }
}

/// `n` with an SI suffix: 950, 12.3k, 4.56M, 1.23G.
fn si(n: f64) -> String {
    match n {
        n if n >= 1e9 => format!("{:.2}G", n / 1e9),
        n if n >= 1e6 => format!("{:.2}M", n / 1e6),
        n if n >= 1e4 => format!("{:.1}k", n / 1e3),
        n => format!("{n:.0}"),
    }
}

/// Seconds as `1h02m`, `3m07s` or `12s`.
fn clock(s: f64) -> String {
    let s = s.round() as u64;
    match s {
        s if s >= 3600 => format!("{}h{:02}m", s / 3600, s % 3600 / 60),
        s if s >= 60 => format!("{}m{:02}s", s / 60, s % 60),
        s => format!("{s}s"),
    }
}

impl Progress for Bar {
    fn update(&self, stage: &'static str, done: u64, total: u64) {
        if !self.on {
            return;
        }
        let now = Instant::now();
        let (start, done0) = match self.stage.get() {
            Some((s, t, d)) if s == stage && d <= done => (t, d),
            _ => {
                self.stage.set(Some((stage, now, done)));
                (now, done)
            }
        };
        if self.last.get().is_some_and(|t| t.elapsed().as_millis() < 100 && done < total) {
            return;
        }
        self.last.set(Some(now));
        let pct = if total == 0 { 100.0 } else { 100.0 * done as f64 / total as f64 };
        let secs = (now - start).as_secs_f64();
        let rate = if secs > 0.2 { (done - done0) as f64 / secs } else { 0.0 };
        let eta = if rate > 0.0 && done < total {
            format!(", {} left", clock((total - done) as f64 / rate))
        } else {
            String::new()
        };
        let rate = if rate > 0.0 { format!(" {}/s", si(rate)) } else { String::new() };
        let line = format!("{stage:>10} {pct:5.1}% {}/{}{rate}{eta}", si(done as f64), si(total as f64));
        eprint!("\r{line:78}");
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

//! Spare cores: how many private rollout threads an actor runs beyond the ones its slots call
//! for, from the host's idle time (docs/privacy.md#speed).
//!
//! A private rollout thread waits for its learners for a good part of every step, so a lone
//! actor process leaves a core idle that a second thread would use. Several actor processes
//! on one host fill its cores between them, and an extra thread each then costs more in
//! round trips and switches than it gains. An actor cannot see the others, but it sees the
//! host's idle time (`/proc/stat`): every [`WINDOW`] it adds a thread while at least
//! [`ADD_IDLE`] of a core lay idle, and takes one away once the host has been busy (less
//! than [`DROP_IDLE`] of a core idle) for [`DROP_WINDOWS`] windows in a row. The gap between
//! the two thresholds keeps it from flapping.

use std::time::Duration;

/// How often the count is reconsidered.
pub const WINDOW: Duration = Duration::from_millis(500);

/// Idle cores (averaged over a window) at which one more thread is started.
pub const ADD_IDLE: f64 = 0.4;

/// Idle cores below which a window counts as busy.
pub const DROP_IDLE: f64 = 0.1;

/// Busy windows in a row after which an extra thread is taken away.
pub const DROP_WINDOWS: u32 = 2;

/// The host's CPU time so far, from the first line of `/proc/stat` (in clock ticks).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CpuTimes {
    idle: u64,
    total: u64,
    cpus: u32,
}

impl CpuTimes {
    /// Reads `/proc/stat`; `None` where there is none (not Linux) or it is not as expected.
    pub fn read() -> Option<Self> {
        Self::parse(&std::fs::read_to_string("/proc/stat").ok()?)
    }

    /// Parses `/proc/stat`'s text: the `cpu` line's times and the number of `cpuN` lines.
    pub fn parse(stat: &str) -> Option<Self> {
        let mut lines = stat.lines();
        let mut fields = lines.next()?.split_whitespace();
        if fields.next()? != "cpu" {
            return None;
        }
        // user nice system idle iowait irq softirq steal; guest time is inside user's.
        let t: Vec<u64> = fields
            .take(8)
            .map(|f| f.parse().ok())
            .collect::<Option<_>>()?;
        if t.len() < 5 {
            return None;
        }
        let cpus = lines
            .take_while(|l| l.starts_with("cpu"))
            .filter(|l| l.as_bytes().get(3).is_some_and(u8::is_ascii_digit))
            .count() as u32;
        Some(Self {
            idle: t[3] + t[4],
            total: t.iter().sum(),
            cpus: cpus.max(1),
        })
    }

    /// Cores idle on average between `before` and these times; `None` if no time passed.
    pub fn idle_cores_since(&self, before: &Self) -> Option<f64> {
        let total = self.total.checked_sub(before.total).filter(|&t| t > 0)?;
        let idle = self.idle.saturating_sub(before.idle).min(total);
        Some(idle as f64 / total as f64 * f64::from(self.cpus))
    }
}

/// Extra threads now, and the busy windows seen in a row.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Spare {
    /// Threads beyond the slots' own.
    pub extra: usize,
    busy: u32,
}

impl Spare {
    /// The count for the next window, from the last one's idle cores, at most `max` extra;
    /// back to none when no private episode is running (the next campaign starts afresh).
    pub fn next(self, idle_cores: f64, max: usize, running: bool) -> Self {
        if !running {
            return Self::default();
        }
        let busy = if idle_cores < DROP_IDLE {
            self.busy + 1
        } else {
            0
        };
        if idle_cores >= ADD_IDLE && self.extra < max {
            Self {
                extra: self.extra + 1,
                busy: 0,
            }
        } else if busy >= DROP_WINDOWS && self.extra > 0 {
            Self {
                extra: self.extra - 1,
                busy: 0,
            }
        } else {
            Self {
                extra: self.extra.min(max),
                busy,
            }
        }
    }
}

/// Extra threads an actor may add: up to one per core (and per slot), at most four threads
/// in all, beyond the `base` its slots call for.
pub fn max_extra(base: usize, slots: usize, cores: usize) -> usize {
    cores.min(slots).min(4).saturating_sub(base.max(1))
}

#[cfg(test)]
mod tests {
    use super::*;

    const STAT: &str = "cpu  100 5 50 800 40 1 4 0 0 0\n\
                        cpu0 50 2 25 400 20 1 2 0 0 0\n\
                        cpu1 50 3 25 400 20 0 2 0 0 0\n\
                        intr 12345\nctxt 999\n";

    #[test]
    fn the_hosts_idle_time_is_read_as_cores_idle_between_two_readings() {
        let a = CpuTimes::parse(STAT).unwrap();
        assert_eq!(a.cpus, 2);
        assert_eq!((a.idle, a.total), (840, 1000));
        // 200 ticks later, 50 of them idle (30 idle + 20 iowait): a quarter of 2 cores.
        let b = CpuTimes::parse(&STAT.replacen("cpu  100 5 50 800 40", "cpu  200 5 100 830 60", 1))
            .unwrap();
        let idle = b.idle_cores_since(&a).unwrap();
        assert!((idle - 0.5).abs() < 1e-9, "{idle}");
        assert_eq!(a.idle_cores_since(&a), None, "no time passed");
        assert_eq!(CpuTimes::parse("intr 1\n"), None);
        assert_eq!(CpuTimes::parse("cpu 1 x 3 4 5\n"), None);
    }

    #[test]
    fn a_thread_is_added_while_a_core_idles_and_taken_away_only_after_busy_windows_in_a_row() {
        let s = Spare::default();
        let s = s.next(0.6, 1, true);
        assert_eq!(s.extra, 1, "idle core: one more thread");
        assert_eq!(s.next(0.9, 1, true).extra, 1, "never beyond max");
        // In between the thresholds it stays.
        assert_eq!(s.next(0.2, 1, true).extra, 1);
        // One busy window is not enough; two in a row are; an idle one in between resets.
        let once = s.next(0.05, 1, true);
        assert_eq!(once.extra, 1);
        assert_eq!(once.next(0.2, 1, true).next(0.05, 1, true).extra, 1);
        assert_eq!(once.next(0.05, 1, true).extra, 0);
        // No private episode running: back to none.
        assert_eq!(s.next(1.5, 1, false), Spare::default());
        assert_eq!(Spare::default().next(1.0, 0, true).extra, 0, "max 0");
    }

    #[test]
    fn extra_threads_stop_at_one_per_core_one_per_slot_and_four_in_all() {
        assert_eq!(max_extra(1, 8, 2), 1);
        assert_eq!(max_extra(1, 1, 2), 0, "one slot: nothing to split");
        assert_eq!(max_extra(4, 128, 16), 0);
        assert_eq!(max_extra(1, 64, 16), 3);
        assert_eq!(max_extra(0, 8, 1), 0);
    }
}

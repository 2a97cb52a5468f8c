//! What the dashboard keeps between polls, held in the service's state, and how much of it.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::Value;

/// An `/api/state` answer younger than this is answered again: however many pages (or
/// requests) come, the coordinator builds at most a few per second.
pub const STATE_EVERY: Duration = Duration::from_millis(500);
/// How often the dashboard asks each learner for its `Info`, at most.
pub const INFO_EVERY: Duration = Duration::from_secs(2);
/// Points per learning curve sent to a page (longer runs are thinned evenly).
pub const CURVE_POINTS: usize = 1500;
/// NMACs of recent episodes put on the map.
pub const RECENT_NMACS: usize = 300;
/// Training episodes the policy lag on the page is the mean over.
pub const LAG_WINDOW: usize = 100;
/// Relayed weights kept per shared company, to re-simulate the latest episodes.
pub const WEIGHTS_KEPT: usize = 4;

/// Learners as (fleet, address), sorted.
pub(super) type Learners = Vec<(String, String)>;

/// What the dashboard keeps between polls.
#[derive(Default)]
pub struct DashboardCache {
    /// Learners' `Info`, when it was asked, and of which learners (fleet, address).
    pub(super) info: Option<(Instant, Learners, Value)>,
    /// The latest re-simulated episode: its id and the page's JSON for it.
    pub(super) latest: Option<(String, Value)>,
    /// The last `/api/state` answer and when it was made.
    pub(super) state: Option<(Instant, Arc<String>)>,
}

/// The dashboard's state in the service: the cache, and a gate so that one re-simulation
/// runs at a time however many pages ask (the others then find it in the cache).
#[derive(Default)]
pub struct SharedCache {
    pub(super) cache: Mutex<DashboardCache>,
    pub(super) resim: Mutex<()>,
}

//! Connecting to skysep servers: every channel has a connect timeout, a per-call deadline and
//! HTTP/2 keepalives; reconnection backs off exponentially.

use std::time::Duration;

use tonic::transport::{Channel, Endpoint};

/// Deadline of unary calls.
pub const CALL_DEADLINE: Duration = Duration::from_secs(10);

/// A lazily connecting channel to `addr` (`http://host:port`).
pub fn channel(addr: &str) -> Result<Channel, tonic::transport::Error> {
    Ok(endpoint(addr)?.connect_lazy())
}

/// The endpoint to `addr` with skysep's timeouts and keepalives.
pub fn endpoint(addr: &str) -> Result<Endpoint, tonic::transport::Error> {
    Ok(Endpoint::from_shared(addr.to_string())?
        .connect_timeout(Duration::from_secs(3))
        .tcp_nodelay(true)
        .http2_keep_alive_interval(Duration::from_secs(10))
        .keep_alive_timeout(Duration::from_secs(20))
        .keep_alive_while_idle(true))
}

/// A request with the standard deadline.
pub fn request<T>(msg: T) -> tonic::Request<T> {
    let mut r = tonic::Request::new(msg);
    r.set_timeout(CALL_DEADLINE);
    r
}

/// Exponential backoff with jitter: a ceiling of 100 ms doubling to 5 s, each wait drawn
/// uniformly from [ceiling / 2, ceiling], so peers that lost the same server at the same
/// moment (a restart) do not come back in lockstep.
#[derive(Debug, Clone)]
pub struct Backoff {
    next: Duration,
}

impl Default for Backoff {
    fn default() -> Self {
        Self {
            next: Duration::from_millis(100),
        }
    }
}

impl Backoff {
    /// The wait before the next attempt; each call doubles the ceiling up to 5 s.
    pub fn next_delay(&mut self) -> Duration {
        use rand::Rng;
        let ceiling = self.next;
        self.next = (self.next * 2).min(Duration::from_secs(5));
        ceiling.mul_f64(rand::rng().random_range(0.5..=1.0))
    }

    /// Back to the first delay after a success.
    pub fn reset(&mut self) {
        *self = Self::default();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_to_a_cap_with_jitter_and_resets() {
        let ceilings = [100, 200, 400, 800, 1600, 3200, 5000, 5000];
        let mut b = Backoff::default();
        for c in ceilings {
            let d = b.next_delay().as_secs_f64() * 1e3;
            assert!(
                (c as f64 / 2.0..=c as f64).contains(&d),
                "{d} ms for ceiling {c}"
            );
        }
        // Two peers that fail together wait differently (40 draws all equal: never).
        let waits: Vec<Duration> = (0..40).map(|_| b.next_delay()).collect();
        assert!(waits.iter().any(|w| *w != waits[0]), "no jitter: {waits:?}");
        b.reset();
        assert!(b.next_delay() <= Duration::from_millis(100));
    }
}

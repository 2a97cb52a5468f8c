//! `Act` on the Act connection (docs/privacy.md#the-act-connection): the requests and answers
//! of the `Act` stream, checked and decided by the same code, framed on a TLS connection
//! without HTTP/2. Whatever would end the stream with a status ends the connection with that
//! status in a last frame.

use std::collections::HashMap;
use std::sync::Arc;

use skysep_node::act_wire::{self, FrameError};
use skysep_node::identity::Peer;
use skysep_node::server::{SideIo, SideListener, SideProtocol};
use skysep_proto::v1;
use tokio::io::{AsyncWrite, AsyncWriteExt};
use tonic::Status;

use crate::service::state::LearnerService;

/// How long the last frame and the TLS close may take before the connection is just dropped.
const END_DEADLINE: std::time::Duration = std::time::Duration::from_secs(1);

impl LearnerService {
    /// The Act connection as a protocol beside this learner's gRPC, for its server's guard.
    pub fn act_side_protocol(&self) -> SideProtocol {
        let svc = self.clone();
        SideProtocol {
            alpn: act_wire::ALPN,
            path: act_wire::ACT_PATH,
            serve: Arc::new(move |stream, peer, on| {
                let svc = svc.clone();
                Box::pin(async move { svc.serve_act_connection(stream, peer, on).await })
            }),
        }
    }

    /// Serves one Act connection (come in `on` the port or the Act socket) until the actor
    /// closes it or a status ends it.
    pub async fn serve_act_connection(
        &self,
        mut conn: Box<dyn SideIo>,
        peer: Result<Peer, Status>,
        on: SideListener,
    ) {
        let end = match peer {
            Ok(peer) => {
                if on == SideListener::Socket {
                    self.shared.metrics.act_socket_connections.inc();
                }
                self.act_frames(&mut conn, peer).await
            }
            Err(st) => Some(st),
        };
        if let Some(st) = end {
            tracing::debug!(code = ?st.code(), message = st.message(), "Act connection ended");
            let last = v1::ActFrame {
                response: None,
                end: Some(v1::ActEnd {
                    code: st.code() as i32,
                    message: st.message().to_string(),
                }),
            };
            let _ = tokio::time::timeout(END_DEADLINE, async {
                act_wire::write_frame(&mut conn, &last, &mut Vec::new()).await?;
                conn.shutdown().await
            })
            .await;
        }
    }

    /// Answers `conn`'s requests in order; the status that ends it (`None`: the actor closed
    /// it between requests, or it broke).
    async fn act_frames<S>(&self, conn: &mut S, peer: Peer) -> Option<Status>
    where
        S: tokio::io::AsyncRead + AsyncWrite + Unpin,
    {
        let s = &self.shared;
        let max = s.settings.act.streams;
        let Some(_slot) = s.batcher.open_stream(max) else {
            tracing::warn!(target: "skysep::audit", event = "limit", limit = "act_streams", value = max, peer = %peer, "Act refused");
            return Some(Status::resource_exhausted(format!(
                "{max} Act streams are open on this learner (the limit, --max-act-streams)"
            )));
        };
        s.metrics.act_streams.inc();
        let idle = s.settings.limits.stream_idle;
        let mut open = HashMap::new();
        let (mut inbuf, mut outbuf) = (Vec::new(), Vec::new());
        loop {
            let read = act_wire::read_frame(conn, skysep_proto::MAX_MESSAGE_BYTES, &mut inbuf);
            match self.act_wait(read).await {
                Err(st) => return Some(st),
                Ok(Ok(true)) => {}
                Ok(Ok(false)) => return None,
                Ok(Err(FrameError::TooLong { len, max })) => {
                    return Some(Status::resource_exhausted(format!(
                        "Act frame of {len} bytes; the limit is {max}"
                    )));
                }
                Ok(Err(FrameError::Io(e))) => {
                    tracing::debug!(peer = %peer, error = %e, "Act connection broke");
                    return None;
                }
            }
            let req = match <v1::ActRequest as prost::Message>::decode(&inbuf[..]) {
                Ok(r) => r,
                Err(e) => {
                    return Some(Status::invalid_argument(format!(
                        "Act frame is not an ActRequest: {e}"
                    )));
                }
            };
            let resp = match self.act_request(&peer, req, &mut open).await {
                Ok(r) => r,
                Err(st) => return Some(st),
            };
            let frame = v1::ActFrame {
                response: Some(resp),
                end: None,
            };
            // An actor that stops reading is dropped after the idle bound, not waited on.
            match tokio::time::timeout(idle, act_wire::write_frame(conn, &frame, &mut outbuf)).await
            {
                Ok(Ok(())) => {}
                Ok(Err(e)) => {
                    tracing::debug!(peer = %peer, error = %e, "Act connection broke");
                    return None;
                }
                Err(_) => return None,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::settings::LearnerSettings;
    use crate::service::testing;
    use tokio::io::AsyncWriteExt;

    /// Runs `act_frames` on one end of a pipe; the other end, and the task's outcome.
    fn serve(
        settings: LearnerSettings,
    ) -> (
        tokio::io::DuplexStream,
        tokio::task::JoinHandle<Option<Status>>,
    ) {
        serve_buffered(settings, 1 << 16)
    }

    /// [`serve`] on a pipe that holds `bytes` in each direction.
    fn serve_buffered(
        settings: LearnerSettings,
        bytes: usize,
    ) -> (
        tokio::io::DuplexStream,
        tokio::task::JoinHandle<Option<Status>>,
    ) {
        let svc = testing::learner(settings);
        let (ours, mut theirs) = tokio::io::duplex(bytes);
        let task = tokio::spawn(async move { svc.act_frames(&mut theirs, Peer::Insecure).await });
        (ours, task)
    }

    async fn answer(c: &mut tokio::io::DuplexStream) -> v1::ActFrame {
        let mut buf = Vec::new();
        assert!(act_wire::read_frame(c, 1 << 24, &mut buf).await.unwrap());
        <v1::ActFrame as prost::Message>::decode(&buf[..]).unwrap()
    }

    #[tokio::test]
    async fn a_connection_answers_each_request_in_order_and_refuses_a_bad_step_alone() {
        let (mut c, task) = serve(LearnerSettings::default());
        let mut buf = Vec::new();
        let open = v1::ActRequest {
            open: vec![v1::ActOpen {
                handle: 5,
                fleet: LearnerSettings::default().fleet,
                episode_id: "e1".into(),
                seed: 3,
                ..Default::default()
            }],
            ..Default::default()
        };
        act_wire::write_frame(&mut c, &open, &mut buf)
            .await
            .unwrap();
        let a = answer(&mut c).await.response.unwrap();
        assert_eq!(a.opened.len(), 1, "{a:?}");
        let step = |step: u32, rows: usize| v1::ActRequest {
            step: vec![testing::act_step(5, step, rows)],
            ..Default::default()
        };
        act_wire::write_frame(&mut c, &step(0, 2), &mut buf)
            .await
            .unwrap();
        let a = answer(&mut c).await.response.unwrap();
        assert_eq!(
            (
                a.decision.len(),
                a.decision[0].step,
                a.decision[0].actions.len()
            ),
            (1, 0, 2)
        );
        // Out of order: that episode is refused, the connection goes on.
        act_wire::write_frame(&mut c, &step(7, 2), &mut buf)
            .await
            .unwrap();
        let a = answer(&mut c).await.response.unwrap();
        assert_eq!(a.refused.len(), 1);
        assert!(a.refused[0].message.contains("out of order"), "{a:?}");
        drop(c);
        assert!(
            task.await.unwrap().is_none(),
            "closed by the actor between requests"
        );
    }

    #[tokio::test]
    async fn a_frame_over_the_limit_or_not_a_request_ends_the_connection_with_its_status() {
        let (mut c, task) = serve(LearnerSettings::default());
        c.write_all(&(skysep_proto::MAX_MESSAGE_BYTES as u32 + 1).to_be_bytes())
            .await
            .unwrap();
        let st = task.await.unwrap().expect("a status ends it");
        assert_eq!(st.code(), tonic::Code::ResourceExhausted);
        assert!(st.message().contains("the limit is 8388608"), "{st:?}");

        let (mut c, task) = serve(LearnerSettings::default());
        // Field 1 (open) as a varint: not what an ActRequest can hold.
        c.write_all(&[0, 0, 0, 2, 0x08, 0x01]).await.unwrap();
        let st = task.await.unwrap().expect("a status ends it");
        assert_eq!(st.code(), tonic::Code::InvalidArgument);
        assert!(st.message().contains("not an ActRequest"), "{st:?}");
    }

    #[tokio::test]
    async fn a_silent_connection_is_ended_after_the_idle_bound() {
        let mut settings = LearnerSettings::default();
        settings.limits.stream_idle = std::time::Duration::from_millis(50);
        let (_c, task) = serve(settings);
        let st = task.await.unwrap().expect("a status ends it");
        assert_eq!(st.code(), tonic::Code::DeadlineExceeded);
        assert!(st.message().contains("--stream-idle-s"), "{st:?}");
    }

    #[tokio::test]
    async fn an_actor_that_stops_reading_is_dropped_after_the_idle_bound() {
        let mut settings = LearnerSettings::default();
        settings.limits.stream_idle = std::time::Duration::from_millis(50);
        let fleet = settings.fleet.clone();
        // Room for a few answers only: the learner's writes block once the actor stops reading.
        let (mut c, task) = serve_buffered(settings, 256);
        let mut buf = Vec::new();
        let open = v1::ActRequest {
            open: vec![v1::ActOpen {
                handle: 1,
                fleet,
                episode_id: "e1".into(),
                ..Default::default()
            }],
            ..Default::default()
        };
        act_wire::write_frame(&mut c, &open, &mut buf)
            .await
            .unwrap();
        let mut sent = 1;
        for k in 0..200 {
            let step = v1::ActRequest {
                step: vec![testing::act_step(1, k, 8)],
                ..Default::default()
            };
            // Once the learner has stopped taking requests its side of the pipe fills too.
            let write = act_wire::write_frame(&mut c, &step, &mut buf);
            match tokio::time::timeout(std::time::Duration::from_millis(200), write).await {
                Ok(Ok(())) => sent += 1,
                _ => break,
            }
        }
        assert!(
            sent < 200,
            "the learner took {sent} requests without being read"
        );
        let end = tokio::time::timeout(std::time::Duration::from_secs(10), task)
            .await
            .expect("the learner dropped the connection instead of waiting on it");
        assert!(
            end.unwrap().is_none(),
            "dropped, with no last frame to write"
        );
    }
}

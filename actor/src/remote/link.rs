//! One learner's side of a group: its `Act` round trips (one response per request, in
//! order, each within its deadline), over the Act connection where the learner offers it
//! and the gRPC `Act` stream otherwise, and the handles of the group's episodes on it.

use skysep_node::act_wire::{self, ActConnection};
use skysep_proto::v1;
use tokio::sync::mpsc;

use crate::remote::episode::{ACT_STEP_DEADLINE, Connector, Route};

/// An open way to ask one learner: one response per request, in order.
pub(super) enum Stream {
    /// The gRPC `Act` stream.
    Grpc {
        tx: mpsc::Sender<v1::ActRequest>,
        rx: tonic::Streaming<v1::ActResponse>,
    },
    /// The Act connection (docs/privacy.md#the-act-connection).
    Connection {
        conn: Box<ActConnection>,
        buf: Vec<u8>,
    },
}

impl Stream {
    /// Opens the Act connection if the route has one and the learner speaks it (`route`'s
    /// `connection` is dropped when it does not, so later opens go straight to the stream),
    /// else the `Act` stream.
    pub(super) async fn open(route: &mut Route) -> Result<Self, String> {
        if let Some(d) = &route.connection {
            let addr = &d.addr;
            let dial = act_wire::connect(&d.files, addr, &d.server, d.socket.as_deref());
            match tokio::time::timeout(ACT_STEP_DEADLINE, dial).await {
                Ok(Ok(Some(conn))) => {
                    return Ok(Self::Connection {
                        conn: Box::new(conn),
                        buf: Vec::new(),
                    });
                }
                Ok(Ok(None)) => {
                    tracing::info!(%addr, "learner does not offer the Act connection; using the Act stream");
                    route.connection = None;
                }
                Ok(Err(e)) => return Err(e),
                Err(_) => {
                    return Err(format!(
                        "Act connection: no handshake with the learner in {} s",
                        ACT_STEP_DEADLINE.as_secs()
                    ));
                }
            }
        }
        let (tx, out) = mpsc::channel(4);
        let mut client = route.grpc.clone();
        let call = client.act(tokio_stream::wrappers::ReceiverStream::new(out));
        match tokio::time::timeout(ACT_STEP_DEADLINE, call).await {
            Ok(Ok(r)) => Ok(Self::Grpc {
                tx,
                rx: r.into_inner(),
            }),
            Ok(Err(st)) => Err(format!("{:?}: {}", st.code(), st.message())),
            Err(_) => Err(format!(
                "Act: no answer from the learner in {} s",
                ACT_STEP_DEADLINE.as_secs()
            )),
        }
    }

    /// Whether a request is written only while the group next waits on its runtime (the
    /// `Act` stream's tasks write it), so that [`crate::remote::group::send`] must yield.
    pub(super) fn writes_later(&self) -> bool {
        matches!(self, Self::Grpc { .. })
    }

    /// Sends `req`: on the Act connection it is on the wire when this returns; on the `Act`
    /// stream it is queued, and the group's runtime writes it out while the group next waits.
    pub(super) async fn send(&mut self, req: v1::ActRequest) -> Result<(), String> {
        match self {
            Self::Grpc { tx, .. } => tx
                .send(req)
                .await
                .map_err(|_| "Act stream closed".to_string()),
            Self::Connection { conn, buf } => {
                let write = act_wire::write_frame(conn.as_mut(), &req, buf);
                match tokio::time::timeout(ACT_STEP_DEADLINE, write).await {
                    Ok(Ok(())) => Ok(()),
                    Ok(Err(e)) => Err(format!("Act connection: {e}")),
                    Err(_) => Err(format!(
                        "Act connection: the learner took no request in {} s",
                        ACT_STEP_DEADLINE.as_secs()
                    )),
                }
            }
        }
    }

    /// The answer to the oldest request sent and not yet answered.
    pub(super) async fn receive(&mut self) -> Result<v1::ActResponse, String> {
        match self {
            Self::Grpc { rx, .. } => {
                match tokio::time::timeout(ACT_STEP_DEADLINE, rx.message()).await {
                    Ok(Ok(Some(r))) => Ok(r),
                    Ok(Ok(None)) => Err("the learner ended the Act stream".into()),
                    Ok(Err(st)) => Err(format!("{:?}: {}", st.code(), st.message())),
                    Err(_) => Err(format!("no decision in {} s", ACT_STEP_DEADLINE.as_secs())),
                }
            }
            Self::Connection { conn, buf } => {
                let read =
                    act_wire::read_frame(conn.as_mut(), skysep_proto::MAX_MESSAGE_BYTES, buf);
                match tokio::time::timeout(ACT_STEP_DEADLINE, read).await {
                    Ok(Ok(true)) => {}
                    Ok(Ok(false)) => return Err("the learner ended the Act connection".into()),
                    Ok(Err(e)) => return Err(format!("Act connection: {e}")),
                    Err(_) => {
                        return Err(format!("no decision in {} s", ACT_STEP_DEADLINE.as_secs()));
                    }
                }
                let frame = <v1::ActFrame as prost::Message>::decode(&buf[..])
                    .map_err(|e| format!("Act connection: not an ActFrame: {e}"))?;
                match (frame.response, frame.end) {
                    (Some(r), None) => Ok(r),
                    (None, Some(end)) => Err(format!(
                        "{:?}: {}",
                        tonic::Code::from(end.code),
                        end.message
                    )),
                    _ => Err("Act connection: a frame must hold one answer or one end".into()),
                }
            }
        }
    }
}

/// One learner's side of a group: its stream and the group's episodes' handles on it.
pub(super) struct Link {
    pub(super) connect: Connector,
    /// Made on the group's runtime at the first open.
    pub(super) client: Option<Route>,
    pub(super) stream: Option<Stream>,
    pub(super) next_handle: u32,
    /// Handles of episodes ended since the last request.
    pub(super) closing: Vec<u32>,
}

//! One learner's side of a group: its `Act` stream (one response per request, in order,
//! each within its deadline) and the handles of the group's episodes on it.

use skysep_proto::v1::{self, learner_client::LearnerClient};
use tokio::sync::mpsc;
use tonic::transport::Channel;

use crate::remote::episode::{ACT_STEP_DEADLINE, Connector};

/// An open `Act` stream: one response per request, in order.
pub(super) struct Stream {
    pub(super) tx: mpsc::Sender<v1::ActRequest>,
    pub(super) rx: tonic::Streaming<v1::ActResponse>,
}

impl Stream {
    pub(super) async fn open(mut client: LearnerClient<Channel>) -> Result<Self, String> {
        let (tx, out) = mpsc::channel(4);
        let call = client.act(tokio_stream::wrappers::ReceiverStream::new(out));
        match tokio::time::timeout(ACT_STEP_DEADLINE, call).await {
            Ok(Ok(r)) => Ok(Self {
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

    /// Queues `req` on the stream; the group's runtime writes it out while the group next
    /// waits on it.
    pub(super) async fn send(&mut self, req: v1::ActRequest) -> Result<(), String> {
        self.tx
            .send(req)
            .await
            .map_err(|_| "Act stream closed".to_string())
    }

    /// The answer to the oldest request sent and not yet answered.
    pub(super) async fn receive(&mut self) -> Result<v1::ActResponse, String> {
        match tokio::time::timeout(ACT_STEP_DEADLINE, self.rx.message()).await {
            Ok(Ok(Some(r))) => Ok(r),
            Ok(Ok(None)) => Err("the learner ended the Act stream".into()),
            Ok(Err(st)) => Err(format!("{:?}: {}", st.code(), st.message())),
            Err(_) => Err(format!("no decision in {} s", ACT_STEP_DEADLINE.as_secs())),
        }
    }
}

/// One learner's side of a group: its stream and the group's episodes' handles on it.
pub(super) struct Link {
    pub(super) connect: Connector,
    /// Made on the group's runtime at the first open.
    pub(super) client: Option<LearnerClient<Channel>>,
    pub(super) stream: Option<Stream>,
    pub(super) next_handle: u32,
    /// Handles of episodes ended since the last request.
    pub(super) closing: Vec<u32>,
}

//! The supervisor's control service (request-response) and its client.

use crate::domain::{client_node, sweep_if_only_global_mgmt};
use crate::runtime::Runtime;
use anyhow::{anyhow, Result};
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use ipc_types::{ControlRequest, ControlResponse, CONTROL_SERVICE};
use std::time::Duration;

type Factory = iceoryx2::service::port_factory::request_response::PortFactory<
    ipc::Service,
    ControlRequest,
    (),
    ControlResponse,
    (),
>;

fn open(node: &Node<ipc::Service>) -> Result<Factory> {
    let name: ServiceName = CONTROL_SERVICE.try_into().map_err(|e| anyhow!("{e:?}"))?;
    node.service_builder(&name)
        .request_response::<ControlRequest, ControlResponse>()
        .open_or_create()
        .map_err(|e| anyhow!("{CONTROL_SERVICE}: {e:?}"))
}

pub struct ControlServer {
    server: Server<ipc::Service, ControlRequest, (), ControlResponse, ()>,
}

impl ControlServer {
    pub fn new(rt: &Runtime) -> Result<ControlServer> {
        let server = open(&rt.node)?
            .server_builder()
            .create()
            .map_err(|e| anyhow!("control server: {e:?}"))?;
        Ok(ControlServer { server })
    }
    /// Answers every waiting request with `handle`.
    pub fn serve(&self, mut handle: impl FnMut(&ControlRequest) -> ControlResponse) -> Result<()> {
        while let Some(req) = self
            .server
            .receive()
            .map_err(|e| anyhow!("control receive: {e:?}"))?
        {
            let resp = handle(req.payload());
            req.send_copy(resp)
                .map_err(|e| anyhow!("control respond: {e:?}"))?;
        }
        Ok(())
    }
}

/// Sends one request to the supervisor of `pipeline` and waits for its answer.
pub fn request(pipeline: &str, req: ControlRequest, timeout: Duration) -> Result<ControlResponse> {
    let r = request_once(pipeline, req, timeout);
    if r.is_err() {
        // nothing answered: if the pipeline is not running, our node created its global
        // management segment, which iceoryx2 leaves behind
        sweep_if_only_global_mgmt(pipeline);
    }
    r
}

fn request_once(pipeline: &str, req: ControlRequest, timeout: Duration) -> Result<ControlResponse> {
    let (_, node) = client_node(pipeline)?;
    let svc = open(&node)?;
    let client = svc
        .client_builder()
        .create()
        .map_err(|e| anyhow!("control client: {e:?}"))?;
    let deadline = std::time::Instant::now() + timeout;
    let send = || {
        client
            .send_copy(req)
            .map_err(|e| anyhow!("control send: {e:?}"))
    };
    let mut pending = send()?;
    loop {
        if let Some(r) = pending
            .receive()
            .map_err(|e| anyhow!("control receive: {e:?}"))?
        {
            return Ok(*r.payload());
        }
        if std::time::Instant::now() > deadline {
            anyhow::bail!("no supervisor answered in pipeline `{pipeline}` (is it running?)");
        }
        std::thread::sleep(Duration::from_millis(2));
        if pending.number_of_server_connections() == 0 {
            // no server had the request (the supervisor is starting): send it again
            pending = send()?;
        }
    }
}

//! Looking at a running pipeline's topics from outside (`flightctl topic`): a node in the
//! pipeline's domain that opens a topic's service without creating it, counts its ports and
//! takes its samples. It is no stage: no heartbeat, no lifecycle, no doorbell; its subscriber is
//! one more reader, which no writer waits for (lockstep waits only for the stages and the
//! observers that acknowledge ticks).

use crate::domain::{client_node, existing_type_name};
use anyhow::{anyhow, Result};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;
use ipc_types::Message;

/// A topic of a running pipeline, opened for reading (fields drop in order: ports first).
pub struct Peek<T: Message> {
    subscriber: Subscriber<ipc::Service, T, ()>,
    service: PortFactory<ipc::Service, T, ()>,
    _node: Node<ipc::Service>,
}

impl<T: Message> Peek<T> {
    /// Opens `T`'s topic in `pipeline`; `None` when no process of the pipeline has it open.
    /// An error names both types when the running pipeline's differs from this binary's.
    pub fn open(pipeline: &str) -> Result<Option<Self>> {
        let (config, node) = client_node(pipeline)?;
        let spec = T::TOPIC;
        let name: ServiceName = spec
            .name
            .try_into()
            .map_err(|e| anyhow!("service name {}: {e:?}", spec.name))?;
        let service = match node.service_builder(&name).publish_subscribe::<T>().open() {
            Ok(s) => s,
            Err(PublishSubscribeOpenError::DoesNotExist) => return Ok(None),
            Err(PublishSubscribeOpenError::IncompatibleTypes) => {
                let theirs = existing_type_name(&config, spec.name)
                    .unwrap_or_else(|| "an unknown type".into());
                anyhow::bail!(
                    "topic {}: this binary reads {} but the running pipeline `{pipeline}` uses {theirs}",
                    spec.name,
                    T::versioned_name()
                )
            }
            Err(e) => anyhow::bail!("topic {}: cannot open: {e:?}", spec.name),
        };
        let subscriber = service
            .subscriber_builder()
            .buffer_size(spec.max_buffer)
            .history_request(0) // what comes from now on, not the topic's history
            .create()
            .map_err(|e| anyhow!("{}: cannot create subscriber: {e:?}", spec.name))?;
        Ok(Some(Peek {
            subscriber,
            service,
            _node: node,
        }))
    }

    /// Publishers and subscribers of the topic now, this one not counted.
    pub fn ports(&self) -> (usize, usize) {
        let d = self.service.dynamic_config();
        (
            d.number_of_publishers(),
            d.number_of_subscribers().saturating_sub(1),
        )
    }

    /// The next sample, if one is waiting (never blocks).
    pub fn take(&self) -> Result<Option<T>> {
        Ok(self
            .subscriber
            .receive()
            .map_err(|e| anyhow!("{}: receive: {e:?}", T::TOPIC.name))?
            .map(|s| *s.payload()))
    }
}

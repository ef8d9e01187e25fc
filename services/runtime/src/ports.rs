//! Ports: a topic's output side ([`Output`]: publisher and notifier, doorbells, a shadow's held
//! outputs, samples loaned ahead) and its input side ([`Input`]: subscriber and listener, loss
//! counts), and how a [`Runtime`] opens them from the topic table.

use crate::bell;
use crate::domain::existing_type_name;
use crate::runtime::Runtime;
use crate::wake::Wake;
use crate::{Clock, Pending};
use anyhow::{anyhow, Result};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use ipc_types::*;
use std::cell::Cell;
use std::collections::VecDeque;

/// The output side of a topic: a publisher and the notifier that wakes its consumers.
pub struct Output<T: Message> {
    /// A sample loaned ahead of the next send ([`Runtime::prepare_outputs`]), or none (before
    /// the publisher: given back before the port closes).
    ready: std::rc::Rc<std::cell::RefCell<Option<Loaned<T>>>>,
    publisher: std::rc::Rc<Publisher<ipc::Service, T, ()>>,
    notifier: Notifier<ipc::Service>,
    instance: u64,
    seq: u64,
    /// A shadow instance holds its outputs instead of sending them (see [`crate::swap`]).
    held: Option<VecDeque<T>>,
    /// After a hand-over at tick H: outputs of ticks before H are dropped (the old instance
    /// sent them; a shadow that was still behind at the hand-over steps them for its state).
    live_from: Option<u64>,
    /// The topic's doorbell (lockstep), rung after every send.
    bell: Option<(std::sync::Arc<bell::Bells>, usize)>,
    /// The due-tick bell this topic also rings, and the output whose due ticks it rings on
    /// ([`bell::DUE`]).
    due_bell: Option<(usize, &'static TopicSpec)>,
}

/// A sample of `T` loaned from its publisher, not yet written.
type Loaned<T> =
    iceoryx2::sample_mut_uninit::SampleMutUninit<ipc::Service, std::mem::MaybeUninit<T>, ()>;

/// Outputs a shadow instance keeps (more than the ticks between its step and the hand-over).
const HELD_MAX: usize = 64;

impl<T: Message> Output<T> {
    /// Stamps the header (instance, sequence), sends, and wakes the consumers. While held (a
    /// shadow instance), keeps the message instead.
    pub fn publish(&mut self, msg: T) -> Result<()> {
        if let Some(h) = self.held.as_mut() {
            if h.len() == HELD_MAX {
                h.pop_front();
            }
            h.push_back(msg);
            return Ok(());
        }
        if self.live_from.is_some_and(|f| msg.header().tick < f) {
            return Ok(());
        }
        self.send(msg)
    }

    /// From now on keep outputs instead of sending them (shadow mode).
    pub fn hold(&mut self) {
        self.held = Some(VecDeque::new());
    }

    /// Ends shadow mode at the hand-over tick: sends the kept outputs of ticks `>= from`
    /// (the old instance published everything before), drops the others, and from now on sends
    /// every output of tick `>= from` (outputs of earlier ticks, stepped after the hand-over by a
    /// shadow that was behind, are dropped). Returns how many were sent.
    pub fn release(&mut self, from: u64) -> Result<usize> {
        self.live_from = Some(from);
        let mut n = 0;
        if let Some(h) = self.held.take() {
            for m in h.into_iter().filter(|m| m.header().tick >= from) {
                self.send(m)?;
                n += 1;
            }
        }
        Ok(n)
    }

    fn send(&mut self, mut msg: T) -> Result<()> {
        self.seq += 1;
        let h = msg.header_mut();
        h.instance_id = self.instance;
        h.seq = self.seq;
        let tick = h.tick;
        // the sample loaned ahead (Runtime::prepare_outputs), or one loaned now
        let ready = self.ready.borrow_mut().take();
        let sample = match ready {
            Some(s) => s,
            None => self
                .publisher
                .loan_uninit()
                .map_err(|e| anyhow!("{}: loan failed: {e:?}", T::TOPIC.name))?,
        };
        sample
            .write_payload(msg)
            .send()
            .map_err(|e| anyhow!("{}: send failed: {e:?}", T::TOPIC.name))?;
        self.notifier
            .notify()
            .map_err(|e| anyhow!("{}: notify failed: {e:?}", T::TOPIC.name))?;
        if let Some((b, topic)) = &self.bell {
            b.ring(*topic);
            if let Some((slot, output)) = self.due_bell {
                if output.due(tick) {
                    b.ring(slot);
                }
            }
        }
        Ok(())
    }
    pub fn sent(&self) -> u64 {
        self.seq
    }
    /// Connects new subscribers now and hands them the topic's history (iceoryx2 delivers history
    /// from the publisher side, on its next send or here): a restarted consumer gets the sample
    /// its predecessor died on, even while this publisher waits for the pipeline to move.
    pub fn refresh(&self) {
        use iceoryx2::port::update_connections::UpdateConnections;
        if let Err(e) = self.publisher.update_connections() {
            tracing::debug!("{}: update_connections: {e:?}", T::TOPIC.name);
        }
    }
}

/// The input side of a topic: a subscriber and the listener of its events.
pub struct Input<T: Message> {
    subscriber: Subscriber<ipc::Service, T, ()>,
    listener: Listener<ipc::Service>,
    received: Cell<u64>,
    /// Sequence gaps seen (samples overwritten before they were read), per publisher instance.
    lost: Cell<u64>,
    last_seq: Cell<Option<(u64, u64)>>,
}

impl<T: Message> Input<T> {
    /// The next sample, if any (never blocks).
    pub fn take(&self) -> Result<Option<T>> {
        match self.subscriber.receive() {
            Ok(Some(s)) => {
                let m = *s.payload();
                self.received.set(self.received.get() + 1);
                let h = m.header();
                if let Some((inst, seq)) = self.last_seq.get() {
                    if inst == h.instance_id && h.seq > seq + 1 {
                        self.lost.set(self.lost.get() + h.seq - seq - 1);
                    }
                }
                self.last_seq.set(Some((h.instance_id, h.seq)));
                Ok(Some(m))
            }
            Ok(None) => Ok(None),
            Err(e) => Err(anyhow!("{}: receive failed: {e:?}", T::TOPIC.name)),
        }
    }
    /// Drains every waiting sample into `q`.
    pub fn drain_into(&self, q: &mut Pending<T>) -> Result<usize> {
        let mut n = 0;
        while let Some(m) = self.take()? {
            if q.push(m) {
                n += 1;
            }
        }
        Ok(n)
    }
    pub fn received(&self) -> u64 {
        self.received.get()
    }
    /// Samples lost to overwriting (sequence gaps of one publisher instance).
    pub fn lost(&self) -> u64 {
        self.lost.get()
    }
}

impl<T: Message> Wake for Input<T> {
    fn listener(&self) -> &Listener<ipc::Service> {
        &self.listener
    }
    fn pending(&self) -> Option<bool> {
        Some(self.subscriber.has_samples().unwrap_or(false))
    }
    fn topic(&self) -> Option<usize> {
        Some(topic_index(T::TOPIC))
    }
}

impl Runtime {
    fn open_pubsub<T: Message>(
        &self,
    ) -> Result<iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, T, ()>>
    {
        let spec = T::TOPIC;
        let name: ServiceName = spec
            .name
            .try_into()
            .map_err(|e| anyhow!("service name {}: {e:?}", spec.name))?;
        self.node
            .service_builder(&name)
            .publish_subscribe::<T>()
            .history_size(spec.history)
            .subscriber_max_buffer_size(spec.max_buffer)
            .max_publishers(spec.max_publishers)
            .max_subscribers(spec.max_subscribers)
            .max_nodes(spec.max_nodes)
            .open_or_create()
            .map_err(|e| {
                use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenOrCreateError as E;
                use iceoryx2::service::builder::publish_subscribe::PublishSubscribeOpenError as O;
                match e {
                    E::PublishSubscribeOpenError(O::IncompatibleTypes) => {
                        let theirs = existing_type_name(&self.config, spec.name)
                            .unwrap_or_else(|| "an unknown type".into());
                        anyhow!(
                            "topic {}: message version mismatch: this binary was built with {} but the \
                             running pipeline `{}` uses {theirs}; rebuild this stage against the same ipc-types",
                            spec.name,
                            T::versioned_name(),
                            self.pipeline
                        )
                    }
                    // the topic's QoS (ipc-types' TopicSpec) differs from the running pipeline's
                    E::PublishSubscribeOpenError(
                        q @ (O::DoesNotSupportRequestedMinBufferSize
                        | O::DoesNotSupportRequestedMinHistorySize
                        | O::DoesNotSupportRequestedAmountOfPublishers
                        | O::DoesNotSupportRequestedAmountOfSubscribers
                        | O::DoesNotSupportRequestedAmountOfNodes),
                    ) => anyhow!(
                        "topic {}: QoS mismatch ({q:?}): this binary asks for buffer {}, history {}, \
                         {} publishers, {} subscribers, {} nodes, which the running pipeline `{}` \
                         was not created with; rebuild this stage against the same ipc-types",
                        spec.name,
                        spec.max_buffer,
                        spec.history,
                        spec.max_publishers,
                        spec.max_subscribers,
                        spec.max_nodes,
                        self.pipeline
                    ),
                    e => anyhow!("topic {}: cannot open: {e:?}", spec.name),
                }
            })
    }

    fn open_event(
        &self,
        topic: &TopicSpec,
    ) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>> {
        let name: ServiceName = topic
            .name
            .try_into()
            .map_err(|e| anyhow!("service name {}: {e:?}", topic.name))?;
        self.node
            .service_builder(&name)
            .event()
            // only event id 0 is used; a listener's wait swaps every id's counter up to this
            // maximum (iceoryx2's default 255: 256 atomic swaps, ~15 % of a stage's CPU)
            .event_id_max_value(0)
            .max_notifiers(topic.max_publishers + 2)
            .max_listeners(topic.max_subscribers + 2)
            .max_nodes(topic.max_nodes + 4)
            .open_or_create()
            .map_err(|e| anyhow!("event {}: cannot open: {e:?}", topic.name))
    }

    /// Opens `T`'s topic for writing.
    pub fn publisher<T: Message>(&self) -> Result<Output<T>> {
        let svc = self.open_pubsub::<T>()?;
        let publisher = svc
            .publisher_builder()
            .create()
            .map_err(|e| anyhow!("{}: cannot create publisher: {e:?}", T::TOPIC.name))?;
        let notifier = self
            .open_event(T::TOPIC)?
            .notifier_builder()
            .create()
            .map_err(|e| anyhow!("{}: cannot create notifier: {e:?}", T::TOPIC.name))?;
        let publisher = std::rc::Rc::new(publisher);
        let ready = std::rc::Rc::new(std::cell::RefCell::new(None));
        let (p, r) = (
            std::rc::Rc::downgrade(&publisher),
            std::rc::Rc::downgrade(&ready),
        );
        self.prepares.borrow_mut().push(Box::new(move || {
            let (Some(p), Some(r)) = (p.upgrade(), r.upgrade()) else {
                return false;
            };
            let mut r = r.borrow_mut();
            if r.is_none() {
                // (a failed loan is left to the send, which reports it)
                *r = p.loan_uninit().ok();
            }
            true
        }));
        Ok(Output {
            ready,
            publisher,
            notifier,
            instance: self.instance,
            seq: 0,
            held: None,
            live_from: None,
            bell: self.bells.clone().map(|b| (b, topic_index(T::TOPIC))),
            // (lockstep only: in real time no one sleeps on them)
            due_bell: bell::due_of(topic_index(T::TOPIC)).filter(|_| self.clock == Clock::Lockstep),
        })
    }

    /// Opens `T`'s topic for reading with a buffer of `buffer` samples (observers need more than
    /// [`OBSERVER_WINDOW`]); `history` asks for that many past samples on connection.
    pub fn subscriber<T: Message>(&self, buffer: usize, history: usize) -> Result<Input<T>> {
        let svc = self.open_pubsub::<T>()?;
        let subscriber = svc
            .subscriber_builder()
            .buffer_size(buffer.min(T::TOPIC.max_buffer))
            .history_request(history.min(T::TOPIC.history))
            .create()
            .map_err(|e| anyhow!("{}: cannot create subscriber: {e:?}", T::TOPIC.name))?;
        let listener = self
            .open_event(T::TOPIC)?
            .listener_builder()
            .create()
            .map_err(|e| anyhow!("{}: cannot create listener: {e:?}", T::TOPIC.name))?;
        Ok(Input {
            subscriber,
            listener,
            received: Cell::new(0),
            lost: Cell::new(0),
            last_seq: Cell::new(None),
        })
    }

    /// Loans a sample ahead for every output of this process that has none ready, so that the
    /// next send skips the loan: for times when the process would only wait (real time: after
    /// the anticipation's sleep, well before the input is due). A loan reclaims the samples its
    /// subscribers released and allocates from the publisher's pool, shared memory the other
    /// processes wrote since the last tick: ~2 µs a topic in real time on the AMD EPYC host,
    /// 0.4 µs in lockstep, where it stays in the send (the CPU has no idle time to move it to).
    pub fn prepare_outputs(&self) {
        self.prepares.borrow_mut().retain(|prepare| prepare());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::{domain_config, sweep_shm};
    use crate::testing::{at, lockstep_args};
    use crate::CommonArgs;
    use ipc_types::ImuCal;

    /// A stage built against other topic QoS than the running pipeline's (here a pipeline
    /// whose IMU topic was created with half the buffer) gets a clear error, not iceoryx2's
    /// variant name alone.
    #[test]
    fn a_topic_of_other_qos_fails_with_a_clear_error() {
        let pipeline = format!("qos-{}", std::process::id());
        let config = domain_config(&pipeline).unwrap();
        let node = NodeBuilder::new()
            .config(&config)
            .create::<ipc::Service>()
            .unwrap();
        let spec = &ipc_types::IMU;
        let name: ServiceName = spec.name.try_into().unwrap();
        let old = node
            .service_builder(&name)
            .publish_subscribe::<ImuCal>()
            .history_size(spec.history)
            .subscriber_max_buffer_size(spec.max_buffer / 2)
            .max_publishers(spec.max_publishers)
            .max_subscribers(spec.max_subscribers)
            .max_nodes(spec.max_nodes)
            .create()
            .unwrap();
        let args = CommonArgs {
            pipeline: pipeline.clone(),
            clock: Clock::Lockstep,
            instance: 1,
        };
        let rt = Runtime::new(Stage::Sensors, &args).unwrap();
        let err = match rt.publisher::<ImuCal>() {
            Ok(_) => None,
            Err(e) => Some(format!("{e:#}")),
        };
        drop((rt, old, node));
        sweep_shm(&pipeline);
        let err = err.expect("a publisher on a topic of other QoS must fail");
        assert!(err.contains("QoS mismatch"), "{err}");
        assert!(err.contains(spec.name) && err.contains("rebuild"), "{err}");
    }
    /// A sample loaned ahead is the one the next send uses: the subscriber gets every message
    /// once and in order, whether or not a loan was ready, and an output dropped with a loan
    /// outstanding leaves its runtime's list (and nothing behind in the pipeline).
    #[test]
    fn samples_loaned_ahead_carry_the_next_messages() {
        let pipeline = format!("ahead-{}", std::process::id());
        // (lockstep: no real-time placement or priority for the test's thread)
        let args = |instance| lockstep_args(&pipeline, instance);
        let rx = Runtime::new(Stage::Attitude, &args(1)).unwrap();
        let input = rx.subscriber::<ImuCal>(16, 0).unwrap();
        let tx = Runtime::new(Stage::Sensors, &args(2)).unwrap();
        let mut out = tx.publisher::<ImuCal>().unwrap();
        let _ = input.pending();
        // the lifecycle output and this one
        assert_eq!(tx.prepares.borrow().len(), 2);
        for k in 0..6 {
            if k % 2 == 0 {
                tx.prepare_outputs();
                assert!(out.ready.borrow().is_some(), "a sample loaned ahead at {k}");
            }
            out.publish(at(k)).unwrap();
            assert!(out.ready.borrow().is_none(), "the loan was used at {k}");
        }
        // twice in a row: still one loan, not two (of the publisher's two; a third fails)
        tx.prepare_outputs();
        tx.prepare_outputs();
        let extra = out.publisher.loan_uninit();
        assert!(extra.is_ok(), "one loan held ahead leaves one");
        assert!(
            out.publisher.loan_uninit().is_err(),
            "a second loan held ahead would have left none"
        );
        drop(extra);
        // held (a shadow) the messages wait with the loan; released, the loan carries the first
        out.hold();
        for k in 6..8 {
            out.publish(at(k)).unwrap();
        }
        assert!(out.ready.borrow().is_some());
        assert_eq!(out.release(6).unwrap(), 2);
        assert!(out.ready.borrow().is_none());
        let mut got = Vec::new();
        while let Some(m) = input.take().unwrap() {
            got.push((m.header.tick, m.header.seq));
        }
        drop(out);
        tx.prepare_outputs();
        let left = tx.prepares.borrow().len();
        drop((input, rx, tx));
        sweep_shm(&pipeline);
        assert_eq!(got, (0..8).map(|k| (k, k + 1)).collect::<Vec<_>>());
        assert_eq!(left, 1, "the dropped output leaves the list");
    }
}

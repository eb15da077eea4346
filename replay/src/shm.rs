//! The shared-memory segment channel: actors publish [`Segment`]s, replay subscribes.
//!
//! One iceoryx2 publish-subscribe service per run, named `mscv/<run>/segments`
//! ([`ChannelConfig::service_name`]), so two runs on one machine never mix. Each sample is one
//! segment: a [`WireHeader`] user header (the [`SegmentHeader`] fields plus [`SEGMENT_MAGIC`] and
//! [`LAYOUT_VERSION`]) and an `[f32]` payload in the order of [`Segment::to_payload`].
//!
//! # Delivery
//!
//! Lossless: safe overflow is off and publishers use `RetryUntilDelivered`, so a full subscriber
//! buffer makes the publisher wait instead of dropping. The wait is bounded by
//! [`ChannelConfig::send_timeout_ms`]: a subscriber that stopped draining (stuck, or its process
//! died) turns into [`ReplayError::DeliveryTimeout`] rather than a publisher blocked forever. A
//! publisher with no subscriber at all returns [`ReplayError::NoSubscriber`]; in both cases the
//! segment was not delivered and the caller decides whether to send it again. Publishers start
//! with room for [`ChannelConfig::initial_payload_len`] values and grow by powers of two.
//!
//! Samples of one publisher arrive in the order sent; samples of different publishers interleave.
//!
//! A subscriber connects to a new publisher on its next receive. Up to that moment the
//! publisher's segments wait in the subscriber's buffer; once that is full, [`SegmentPublisher::send`]
//! waits for the connection (within the same timeout). A publisher dropped *before* the subscriber
//! connected takes its undelivered segments with it, and so does one dropped before the
//! subscriber received a first sample out of its newest memory segment (iceoryx2 maps a
//! publisher's memory lazily, on the first sample that lives in it). So a publisher that sent
//! something lingers on drop until [`ChannelConfig::linger_ms`] have passed since its last send:
//! a subscriber that polls more often than that has mapped everything by then, and the segments
//! stay readable after the publisher is gone.
//!
//! # Mismatched builds
//!
//! A peer whose header type has another size or alignment cannot open the service at all
//! ([`ReplayError::IncompatibleService`]): iceoryx2 compares the type name (fixed to
//! `MscvSegmentHeader`), size and alignment. A header of the same size but another meaning is
//! caught per sample by the magic number and layout version ([`ReplayError::HeaderMismatch`]).
//! Bump [`LAYOUT_VERSION`] whenever [`WireHeader`] or the payload order changes.
//!
//! # Dead nodes
//!
//! iceoryx2 keeps its state in `/dev/shm` and `/tmp/iceoryx2`; a process killed with `SIGKILL`
//! leaves its node behind. The nodes this module creates do not clean up after others by
//! themselves: [`SegmentSubscriber::new`] lists the dead nodes, removes their stale resources and
//! logs each one, and the replay service can repeat that with
//! [`SegmentSubscriber::cleanup_dead_nodes`]. The one exception is a publisher that finds the
//! service full of dead peers: it cleans them and tries once more.
//!
//! Nodes never install signal handlers: the process owns `SIGINT` and `SIGTERM`.

use std::mem::MaybeUninit;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use iceoryx2::config::Config as IoxConfig;
use iceoryx2::node::NodeView;
use iceoryx2::port::BackpressureAction;
use iceoryx2::port::publisher::{Publisher, PublisherCreateError};
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::publish_subscribe::{
    PublishSubscribeOpenError, PublishSubscribeOpenOrCreateError,
};
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use mscv_types::{Segment, SegmentHeader};
use serde::{Deserialize, Serialize};
use tracing::{debug, info, warn};

use crate::ReplayError;

/// Thread-safe ports, so that an actor may hand its publisher to a stepping thread.
type Ipc = ipc_threadsafe::Service;
type Factory = PubSubFactory<Ipc, [f32], WireHeader>;
type Port = Publisher<Ipc, [f32], WireHeader>;

/// First field of every [`WireHeader`]: "MSCV" in ASCII.
pub const SEGMENT_MAGIC: u32 = u32::from_be_bytes(*b"MSCV");

/// Version of [`WireHeader`] and of the payload order; bump it on any change of either.
pub const LAYOUT_VERSION: u32 = 1;

/// The user header of a segment sample: the [`SegmentHeader`] behind a magic number and a
/// layout version. `#[repr(C)]` with no padding: 72 bytes, the header's fields at offsets 8 to
/// 71 in their declared order.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct WireHeader {
    /// [`SEGMENT_MAGIC`].
    pub magic: u32,
    /// [`LAYOUT_VERSION`].
    pub layout_version: u32,
    pub header: SegmentHeader,
}

const _: () = assert!(std::mem::size_of::<WireHeader>() == 72);
const _: () = assert!(std::mem::offset_of!(WireHeader, header) == 8);

// SAFETY: `WireHeader` is `#[repr(C)]`, holds no pointer or reference, and is made of integers
// and floats only (`SegmentHeader` is `#[repr(C)]` with u32, u64 and f64 fields), so its bytes
// mean the same in every process that maps them. The derive cannot be used because
// `SegmentHeader` lives in a crate that does not depend on iceoryx2; the type name is the one
// the derive gave before, so peers of earlier builds still match.
unsafe impl ZeroCopySend for WireHeader {
    unsafe fn type_name() -> &'static str {
        "MscvSegmentHeader"
    }
}

impl WireHeader {
    /// The header of this build for `h`.
    pub fn new(h: &SegmentHeader) -> Self {
        WireHeader {
            magic: SEGMENT_MAGIC,
            layout_version: LAYOUT_VERSION,
            header: *h,
        }
    }

    /// The segment header, if the magic number and layout version are this build's.
    pub fn to_segment_header(&self) -> Result<SegmentHeader, ReplayError> {
        if self.magic != SEGMENT_MAGIC || self.layout_version != LAYOUT_VERSION {
            return Err(ReplayError::HeaderMismatch {
                magic: self.magic,
                layout: self.layout_version,
                expected_magic: SEGMENT_MAGIC,
                expected_layout: LAYOUT_VERSION,
            });
        }
        Ok(self.header)
    }
}

/// Settings of the segment channel. Publishers and the subscriber of a run must use the same
/// values: the first to arrive creates the service with them, the others check them.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChannelConfig {
    /// Run name: 1 to 64 of `[A-Za-z0-9_.-]`. The service is `mscv/<run>/segments`.
    pub run: String,
    /// Most publishers (actor processes) at once, dead ones not yet cleaned included.
    #[serde(default = "default_max_publishers")]
    pub max_publishers: usize,
    /// Most subscribers at once: the replay service, plus room for a restart or a monitor.
    #[serde(default = "default_max_subscribers")]
    pub max_subscribers: usize,
    /// Segments a subscriber buffers per publisher before that publisher waits. Each buffered
    /// segment holds a chunk of shared memory in the publisher's pool.
    #[serde(default = "default_subscriber_buffer")]
    pub subscriber_buffer: usize,
    /// Payload values (`f32`) a publisher has room for at first; it grows by powers of two.
    #[serde(default = "default_initial_payload_len")]
    pub initial_payload_len: usize,
    /// How long a send may wait for room in a subscriber's buffer.
    #[serde(default = "default_send_timeout_ms")]
    pub send_timeout_ms: u64,
    /// How long after its last send a dropped publisher waits before it goes (see the module
    /// documentation); 0 does not wait.
    #[serde(default = "default_linger_ms")]
    pub linger_ms: u64,
    /// Prefix of every file iceoryx2 creates (`/dev/shm/<prefix>*`, `/tmp/iceoryx2/...`);
    /// `None` keeps iceoryx2's own (`iox2_`). Nodes under another prefix are invisible, also to
    /// dead-node cleanup, so a separate prefix isolates a run completely (tests use it).
    #[serde(default)]
    pub resource_prefix: Option<String>,
}

fn default_max_publishers() -> usize {
    64
}
fn default_max_subscribers() -> usize {
    2
}
fn default_subscriber_buffer() -> usize {
    64
}
fn default_initial_payload_len() -> usize {
    // a 1000-step Hopper segment is 19,011 values
    1 << 15
}
fn default_send_timeout_ms() -> u64 {
    10_000
}

fn default_linger_ms() -> u64 {
    200
}

fn is_name_char(c: char) -> bool {
    c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.')
}

impl ChannelConfig {
    /// The defaults for run `run`.
    pub fn new(run: impl Into<String>) -> Self {
        ChannelConfig {
            run: run.into(),
            max_publishers: default_max_publishers(),
            max_subscribers: default_max_subscribers(),
            subscriber_buffer: default_subscriber_buffer(),
            initial_payload_len: default_initial_payload_len(),
            send_timeout_ms: default_send_timeout_ms(),
            linger_ms: default_linger_ms(),
            resource_prefix: None,
        }
    }

    /// The defaults for run `run`, with shared-memory names under `prefix` (None: iceoryx2's).
    pub fn with_prefix(run: impl Into<String>, prefix: Option<String>) -> Self {
        ChannelConfig {
            resource_prefix: prefix,
            ..Self::new(run)
        }
    }

    /// Checks every field; the publisher and subscriber constructors call it.
    pub fn validate(&self) -> Result<(), ReplayError> {
        let bad_run = |why| ReplayError::BadRunName {
            name: self.run.clone(),
            why,
        };
        if self.run.is_empty() || self.run.len() > 64 {
            return Err(bad_run("must have 1 to 64 characters"));
        }
        if !self.run.chars().all(is_name_char) {
            return Err(bad_run(
                "only letters, digits, '_', '-' and '.' are allowed",
            ));
        }
        for (field, value) in [
            ("max_publishers", self.max_publishers),
            ("max_subscribers", self.max_subscribers),
            ("subscriber_buffer", self.subscriber_buffer),
            ("initial_payload_len", self.initial_payload_len),
        ] {
            if value == 0 {
                return Err(ReplayError::config(field, "must be positive"));
            }
        }
        if self.send_timeout_ms == 0 {
            return Err(ReplayError::config("send_timeout_ms", "must be positive"));
        }
        if let Some(prefix) = &self.resource_prefix
            && (prefix.is_empty() || prefix.len() > 32 || !prefix.chars().all(is_name_char))
        {
            return Err(ReplayError::config(
                "resource_prefix",
                format!("must be 1 to 32 of [A-Za-z0-9_.-], got {prefix:?}"),
            ));
        }
        Ok(())
    }

    /// `mscv/<run>/segments`.
    pub fn service_name(&self) -> String {
        format!("mscv/{}/segments", self.run)
    }

    pub fn send_timeout(&self) -> Duration {
        Duration::from_millis(self.send_timeout_ms)
    }

    /// The iceoryx2 configuration every node of this channel uses: the global one (file or
    /// defaults) with [`ChannelConfig::resource_prefix`] applied and automatic dead-node cleanup
    /// off, so that cleanup happens where it is logged (see the module documentation).
    pub fn iceoryx_config(&self) -> Result<IoxConfig, ReplayError> {
        self.validate()?;
        let mut config = IoxConfig::global_config().clone();
        if let Some(prefix) = &self.resource_prefix {
            config.global.prefix = FileName::new(prefix.as_bytes())
                .map_err(|e| ReplayError::config("resource_prefix", format!("{e:?}")))?;
        }
        config.global.node.cleanup_dead_nodes_on_creation = false;
        config.global.node.cleanup_dead_nodes_on_destruction = false;
        config.global.service.cleanup_dead_nodes_on_open = false;
        Ok(config)
    }
}

fn transport(op: &'static str, e: impl std::fmt::Debug) -> ReplayError {
    ReplayError::Transport {
        op,
        detail: format!("{e:?}"),
    }
}

fn create_node(config: &IoxConfig, name: &str) -> Result<Node<Ipc>, ReplayError> {
    let name = NodeName::new(name).map_err(|e| transport("node name", e))?;
    NodeBuilder::new()
        .name(&name)
        .config(config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(|e| transport("node creation", e))
}

/// Why opening failed, kept apart so that a publisher can tell "full of dead peers" from the rest.
enum OpenFailure {
    Full(ReplayError),
    Other(ReplayError),
}

fn open_service(node: &Node<Ipc>, config: &ChannelConfig) -> Result<Factory, OpenFailure> {
    let service = config.service_name();
    let name =
        ServiceName::new(&service).map_err(|e| OpenFailure::Other(transport("service name", e)))?;
    node.service_builder(&name)
        .publish_subscribe::<[f32]>()
        .user_header::<WireHeader>()
        .enable_safe_overflow(false)
        .history_size(0)
        .subscriber_max_buffer_size(config.subscriber_buffer)
        .subscriber_max_borrowed_samples(2)
        .max_publishers(config.max_publishers)
        .max_subscribers(config.max_subscribers)
        .max_nodes(config.max_publishers + config.max_subscribers)
        .open_or_create()
        .map_err(|e| {
            use PublishSubscribeOpenError as O;
            let incompatible = |detail: String| ReplayError::IncompatibleService {
                service: service.clone(),
                detail,
            };
            match e {
                PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                    O::IncompatibleTypes,
                ) => OpenFailure::Other(incompatible(
                    "header or payload type differs: peer built from another version".into(),
                )),
                PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                    o @ (O::IncompatibleOverflowBehavior
                    | O::DoesNotSupportRequestedMinBufferSize
                    | O::DoesNotSupportRequestedMinSubscriberBorrowedSamples
                    | O::DoesNotSupportRequestedAmountOfPublishers
                    | O::DoesNotSupportRequestedAmountOfSubscribers
                    | O::DoesNotSupportRequestedAmountOfNodes
                    | O::IncompatibleMessagingPattern
                    | O::VersionMismatch),
                ) => OpenFailure::Other(incompatible(format!(
                    "{o:?}: peers must share one channel config and iceoryx2 version"
                ))),
                PublishSubscribeOpenOrCreateError::PublishSubscribeOpenError(
                    O::ExceedsMaxNumberOfNodes,
                ) => OpenFailure::Full(transport("service open", e)),
                e => OpenFailure::Other(transport("service open", e)),
            }
        })
}

/// A node that [`SegmentSubscriber::new`] or [`SegmentSubscriber::cleanup_dead_nodes`] found dead.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct DeadNode {
    /// iceoryx2's node id.
    pub id: u128,
    /// The process that owned it, when its details were readable.
    pub pid: Option<i64>,
    pub executable: Option<String>,
    pub name: Option<String>,
}

/// What a dead-node cleanup did.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct CleanupReport {
    /// Dead nodes whose stale resources were removed.
    pub cleaned: Vec<DeadNode>,
    /// Dead nodes that could not be cleaned, with the reason (permissions, another cleaner).
    pub failed: Vec<(DeadNode, String)>,
}

/// Lists the dead nodes under `config` and removes their stale resources, logging each.
fn cleanup_dead_nodes(config: &IoxConfig) -> CleanupReport {
    let mut report = CleanupReport::default();
    let listed = Node::<Ipc>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            let details = view.details().as_ref();
            let node = DeadNode {
                id: view.id().value(),
                pid: details.map(|d| i64::from(d.process_id().value())),
                executable: details.map(|d| d.executable().to_string()),
                name: details.map(|d| d.name().to_string()),
            };
            let id = format!("{:x}", node.id);
            match view.try_remove_stale_resources() {
                Ok(()) => {
                    info!(node = %id, pid = ?node.pid, executable = ?node.executable, "removed stale resources of dead node");
                    report.cleaned.push(node);
                }
                Err(iceoryx2::node::NodeCleanupFailure::ResourcesAlreadyCleanedUp) => {}
                Err(e) => {
                    warn!(node = %id, pid = ?node.pid, error = ?e, "cannot remove stale resources of dead node");
                    report.failed.push((node, format!("{e:?}")));
                }
            }
        }
        CallbackProgression::Continue
    });
    if let Err(e) = listed {
        warn!(error = ?e, "cannot list nodes");
    }
    report
}

/// The actor's end of the channel. Send + Sync; one per actor process. Dropping it may wait up to
/// [`ChannelConfig::linger_ms`] (see the module documentation).
///
/// Fields drop in declaration order: the port before the service before the node.
#[derive(Debug)]
pub struct SegmentPublisher {
    publisher: Port,
    service: Factory,
    node: Node<Ipc>,
    service_name: String,
    send_timeout: Duration,
    linger: Duration,
    last_send: Mutex<Option<Instant>>,
}

impl Drop for SegmentPublisher {
    fn drop(&mut self) {
        let last = *self
            .last_send
            .get_mut()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Some(wait) = last.and_then(|t| self.linger.checked_sub(t.elapsed())) {
            debug!(wait_ms = wait.as_millis() as u64, "publisher lingering");
            std::thread::sleep(wait);
        }
    }
}

impl SegmentPublisher {
    /// Opens (or creates) the run's segment service and a publisher on it. If the service is full
    /// of dead peers, cleans them and tries once more.
    pub fn new(config: &ChannelConfig) -> Result<Self, ReplayError> {
        let iox = config.iceoryx_config()?;
        let node = create_node(&iox, "mscv-segment-publisher")?;
        let send_timeout = config.send_timeout();
        let mut retried = false;
        loop {
            let full = match Self::create_port(&node, config, send_timeout) {
                Ok((service, publisher)) => {
                    debug!(service = %config.service_name(), "segment publisher ready");
                    return Ok(SegmentPublisher {
                        publisher,
                        service,
                        node,
                        service_name: config.service_name(),
                        send_timeout,
                        linger: Duration::from_millis(config.linger_ms),
                        last_send: Mutex::new(None),
                    });
                }
                Err(OpenFailure::Other(e)) => return Err(e),
                Err(OpenFailure::Full(e)) => e,
            };
            if retried {
                return Err(full);
            }
            retried = true;
            let state = node.try_cleanup_dead_nodes();
            warn!(
                cleaned = state.cleanups,
                failed = state.failed_cleanups,
                "segment service full, cleaned dead nodes"
            );
        }
    }

    fn create_port(
        node: &Node<Ipc>,
        config: &ChannelConfig,
        send_timeout: Duration,
    ) -> Result<(Factory, Port), OpenFailure> {
        let service = open_service(node, config)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(config.initial_payload_len)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            // RetryUntilDelivered with a deadline: a subscriber that never drains (stuck or
            // killed) must not hold the actor forever
            .set_backpressure_handler(move |info| {
                if info.elapsed_time < send_timeout {
                    BackpressureAction::Retry
                } else {
                    BackpressureAction::DiscardDataAndFail
                }
            })
            .max_loaned_samples(1)
            .create()
            .map_err(|e| match e {
                PublisherCreateError::ExceedsMaxSupportedPublishers => {
                    OpenFailure::Full(transport("publisher creation", e))
                }
                e => OpenFailure::Other(transport("publisher creation", e)),
            })?;
        Ok((service, publisher))
    }

    /// Writes `segment` into shared memory and delivers it to every subscriber, waiting up to the
    /// send timeout for room in a full buffer. The segment is validated first, so a broken one
    /// fails here, at its source.
    ///
    /// Errors: [`ReplayError::NoSubscriber`] (nobody received it),
    /// [`ReplayError::DeliveryTimeout`] (a subscriber did not drain; others may have received it,
    /// and replay drops a resent duplicate), [`ReplayError::Data`], [`ReplayError::Transport`].
    pub fn send(&self, segment: &Segment) -> Result<(), ReplayError> {
        segment.validate()?;
        let deadline = Instant::now() + self.send_timeout;
        let mut idle = 0;
        loop {
            match self.send_once(segment)? {
                0 if self.subscriber_count() > 0 => {
                    // a subscriber registered but not connected yet (it connects on its next
                    // receive) whose buffer is full: iceoryx2 does not wait for it, so we do
                    if Instant::now() >= deadline {
                        return Err(ReplayError::DeliveryTimeout(self.send_timeout));
                    }
                    backoff(&mut idle);
                }
                0 => {
                    return Err(ReplayError::NoSubscriber {
                        service: self.service_name.clone(),
                    });
                }
                _ => {
                    if let Ok(mut last) = self.last_send.lock() {
                        *last = Some(Instant::now());
                    }
                    return Ok(());
                }
            }
        }
    }

    /// One loan, copy and send of a validated segment; the number of subscribers reached.
    fn send_once(&self, segment: &Segment) -> Result<usize, ReplayError> {
        let len = segment.header.payload_len();
        let mut sample = self
            .publisher
            .loan_slice_uninit(len)
            .map_err(|e| transport("loan", e))?;
        *sample.user_header_mut() = WireHeader::new(&segment.header);
        let payload = sample.payload_mut();
        let mut at = 0;
        for part in [
            &segment.obs,
            &segment.noise,
            &segment.actions,
            &segment.logp,
            &segment.rewards,
            &segment.next_obs,
        ] {
            write(&mut payload[at..at + part.len()], part);
            at += part.len();
        }
        if at != len {
            // unreachable after validate(); refuse rather than send uninitialized memory
            return Err(ReplayError::Data(mscv_types::DataError::BadShape {
                field: "payload",
                got: at,
                expected: len,
            }));
        }
        // SAFETY: the loop above wrote all `len` values: validate() matched every part's size to
        // the header, payload_len() is the sum of those sizes, and `at == len` was just checked.
        let sample = unsafe { sample.assume_init() };
        match sample.send() {
            Ok(n) => Ok(n),
            Err(iceoryx2::port::SendError::UnableToDeliver) => {
                Err(ReplayError::DeliveryTimeout(self.send_timeout))
            }
            Err(e) => Err(transport("send", e)),
        }
    }

    /// Subscribers registered on the service (a dead one counts until it is cleaned).
    pub fn subscriber_count(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }

    /// Waits until a subscriber is registered, for instance while the replay service starts.
    pub fn wait_for_subscriber(&self, timeout: Duration) -> Result<(), ReplayError> {
        let start = Instant::now();
        while self.subscriber_count() == 0 {
            if start.elapsed() >= timeout {
                return Err(ReplayError::NoSubscriber {
                    service: self.service_name.clone(),
                });
            }
            std::thread::sleep(Duration::from_millis(1));
        }
        Ok(())
    }

    pub fn service_name(&self) -> &str {
        &self.service_name
    }

    /// iceoryx2's id of this publisher's node (what cleanup reports name).
    pub fn node_id(&self) -> u128 {
        self.node.id().value()
    }
}

/// Waits a little longer each time: spins, then yields, then sleeps 100 us.
fn backoff(idle: &mut u32) {
    match *idle {
        0..64 => std::hint::spin_loop(),
        64..128 => std::thread::yield_now(),
        _ => std::thread::sleep(Duration::from_micros(100)),
    }
    *idle = idle.saturating_add(1);
}

fn write(dst: &mut [MaybeUninit<f32>], src: &[f32]) {
    for (d, &s) in dst.iter_mut().zip(src) {
        d.write(s);
    }
}

/// The replay service's end of the channel.
#[derive(Debug)]
pub struct SegmentSubscriber {
    subscriber: Subscriber<Ipc, [f32], WireHeader>,
    service: Factory,
    node: Node<Ipc>,
    iox: IoxConfig,
    startup_cleanup: CleanupReport,
}

impl SegmentSubscriber {
    /// Cleans the stale resources of dead nodes (logging each), then opens (or creates) the run's
    /// segment service and subscribes. The cleanup is in [`SegmentSubscriber::startup_cleanup`].
    pub fn new(config: &ChannelConfig) -> Result<Self, ReplayError> {
        let iox = config.iceoryx_config()?;
        let startup_cleanup = cleanup_dead_nodes(&iox);
        let node = create_node(&iox, "mscv-segment-subscriber")?;
        let service = open_service(&node, config).map_err(|e| match e {
            OpenFailure::Full(e) | OpenFailure::Other(e) => e,
        })?;
        let subscriber = service
            .subscriber_builder()
            .buffer_size(config.subscriber_buffer)
            .create()
            .map_err(|e| transport("subscriber creation", e))?;
        info!(
            service = %config.service_name(),
            cleaned = startup_cleanup.cleaned.len(),
            "segment subscriber ready"
        );
        Ok(SegmentSubscriber {
            subscriber,
            service,
            node,
            iox,
            startup_cleanup,
        })
    }

    /// The dead-node cleanup done by [`SegmentSubscriber::new`].
    pub fn startup_cleanup(&self) -> &CleanupReport {
        &self.startup_cleanup
    }

    /// Cleans the stale resources of nodes that died since, logging each. Cheap enough to call
    /// every few seconds; it frees the publisher slots of crashed actors.
    pub fn cleanup_dead_nodes(&self) -> CleanupReport {
        cleanup_dead_nodes(&self.iox)
    }

    /// The next segment, if one is waiting. Errors about one sample
    /// ([`ReplayError::is_sample_error`]: a header of another layout, an invalid payload) consume
    /// that sample only and the next call goes on; count them with
    /// [`crate::Replay::count_undecodable`]. A [`ReplayError::Transport`] error means the channel
    /// is broken.
    pub fn receive(&self) -> Result<Option<Segment>, ReplayError> {
        let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| transport("receive", e))?
        else {
            return Ok(None);
        };
        let header = sample.user_header().to_segment_header()?;
        Ok(Some(Segment::from_payload(header, sample.payload())?))
    }

    /// Zero-copy access to the next segment, if one is waiting: calls `f` with its header and its
    /// payload in place in shared memory (in the order of [`Segment::to_payload`], not validated)
    /// and releases the sample when `f` returns. For consumers that copy into storage of their
    /// own; [`SegmentSubscriber::receive`] is the validated, owning path.
    pub fn receive_with<R>(
        &self,
        f: impl FnOnce(&SegmentHeader, &[f32]) -> R,
    ) -> Result<Option<R>, ReplayError> {
        let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| transport("receive", e))?
        else {
            return Ok(None);
        };
        let header = sample.user_header().to_segment_header()?;
        Ok(Some(f(&header, sample.payload())))
    }

    /// Like [`SegmentSubscriber::receive`], waiting up to `timeout` for a segment: it spins
    /// briefly, then yields, then sleeps 100 us between polls, so an idle subscriber costs little
    /// CPU and a busy one little latency.
    pub fn receive_timeout(&self, timeout: Duration) -> Result<Option<Segment>, ReplayError> {
        let start = Instant::now();
        let mut idle = 0u32;
        loop {
            if let Some(segment) = self.receive()? {
                return Ok(Some(segment));
            }
            if start.elapsed() >= timeout {
                return Ok(None);
            }
            backoff(&mut idle);
        }
    }

    /// Connects to publishers that appeared since the last call; [`SegmentSubscriber::receive`]
    /// does this itself. Segments that a publisher sent and then dropped before this subscriber
    /// connected to it are lost with it (see the module documentation).
    pub fn connect(&self) -> Result<(), ReplayError> {
        self.subscriber
            .update_connections()
            .map_err(|e| transport("connect", e))
    }

    /// Publishers registered on the service (dead ones count until cleaned).
    pub fn publisher_count(&self) -> usize {
        self.service.dynamic_config().number_of_publishers()
    }

    /// iceoryx2's id of this subscriber's node.
    pub fn node_id(&self) -> u128 {
        self.node.id().value()
    }
}

#[cfg(test)]
mod tests;

/// Where iceoryx2 keeps its shared-memory files.
const SHM_DIR: &str = "/dev/shm";

/// Removes every shared-memory file of resource prefix `prefix` (e.g. `iox2_rs123x0_`),
/// returning how many. Only for a prefix no live process uses any more: iceoryx2 leaves a
/// management file per prefix behind even after a clean shutdown, and a process killed with
/// SIGKILL leaves its segments too. Tests and tools with prefixes of their own call this when
/// they are done ([`PrefixCleanup`]).
pub fn remove_prefix_files(prefix: &str) -> usize {
    let Ok(dir) = std::fs::read_dir(SHM_DIR) else {
        return 0;
    };
    dir.filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with(prefix))
        .filter(|e| std::fs::remove_file(e.path()).is_ok())
        .count()
}

/// Removes the shared-memory files of every prefix of the form `iox2_<family><pid>...` whose
/// process `<pid>` is gone: what test processes that were killed, or that ended without
/// cleaning up, left behind. Returns how many files went.
pub fn remove_dead_prefix_files(family: &str) -> usize {
    let head = format!("iox2_{family}");
    let Ok(dir) = std::fs::read_dir(SHM_DIR) else {
        return 0;
    };
    dir.filter_map(|e| e.ok())
        .filter(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let Some(rest) = name.strip_prefix(&head) else {
                return false;
            };
            let pid: String = rest.chars().take_while(char::is_ascii_digit).collect();
            !pid.is_empty() && !std::path::Path::new(&format!("/proc/{pid}")).exists()
        })
        .filter(|e| std::fs::remove_file(e.path()).is_ok())
        .count()
}

/// Removes a prefix's shared-memory files when dropped (also when a test panics).
#[derive(Debug)]
pub struct PrefixCleanup(pub String);

impl Drop for PrefixCleanup {
    fn drop(&mut self) {
        remove_prefix_files(&self.0);
    }
}

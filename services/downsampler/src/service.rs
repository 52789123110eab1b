//! The live downsampler (binary `downsampler`): `epuck/sensors` in, one block mean every d_t raw
//! frames out on `epuck/sensors/ds<d_t>`, with [`crate::BlockMean`], the trainer's code.
//!
//! The output topic takes the input's delivery mode (lossless input, lossless output) and
//! carries the attribute `d_t`, which inference services check against their model. Raw-frame
//! gaps are logged as they happen; a block that lost a frame is not published (the reservoir
//! then sees a gap in the block `seq`), and the totals are in the [`Report`].

use crate::{BlockMean, Dropped};
use echoloc_schemas::bus::{self, BusError, Delivery, GapCounter, SeqEvent};
use echoloc_schemas::topic;
use std::time::Duration;

/// Errors of the downsampler service.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// A setting is impossible.
    #[error("invalid {field}: {message}")]
    Setting {
        /// The flag.
        field: &'static str,
        /// What is wrong and what is expected.
        message: String,
    },
}

/// Settings of a downsampler run.
#[derive(Debug, Clone)]
pub struct Settings {
    /// Raw frames per block (≥ 1).
    pub d_t: u32,
    /// iceoryx2 prefix of the run.
    pub iox_prefix: Option<String>,
    /// How long to wait for `epuck/sensors` to appear (and, lossless, for subscribers).
    pub connect_timeout: Duration,
    /// Lossless: how long a send may wait for a full subscriber.
    pub stall_timeout: Duration,
    /// Lossless: subscribers the output must have before the first raw frame is consumed.
    pub min_subscribers: usize,
    /// How often to log the counts.
    pub report_interval: Duration,
}

impl Settings {
    /// Defaults: connect timeout 30 s, stall timeout 30 s, 1 subscriber, a report every 10 s.
    pub fn new(d_t: u32) -> Settings {
        Settings {
            d_t,
            iox_prefix: None,
            connect_timeout: Duration::from_secs(30),
            stall_timeout: Duration::from_secs(30),
            min_subscribers: 1,
            report_interval: Duration::from_secs(10),
        }
    }
}

/// What a run did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct Report {
    /// Raw frames received and the gaps in their `seq`.
    pub input: GapCounter,
    /// Blocks published.
    pub blocks: u64,
    /// Blocks (and their raw frames) not published because a raw frame was missing.
    pub dropped: Dropped,
}

/// Runs until SIGINT/SIGTERM (after publishing what the queued raw frames complete).
pub fn run(settings: &Settings) -> Result<Report, ServiceError> {
    let ds = BlockMean::new(settings.d_t).map_err(|e| ServiceError::Setting {
        field: "d-t",
        message: e.to_string(),
    })?;
    let config = bus::config(settings.iox_prefix.as_deref())?;
    let node = bus::node(&config, &format!("downsampler-ds{}", settings.d_t))?;
    let input = match topic::sensors().open_when_created(&node, settings.connect_timeout) {
        Err(BusError::Interrupted) => return Ok(Report::default()),
        other => other?,
    };
    let delivery = input.delivery();
    let out_topic = topic::downsampled(settings.d_t);
    let output = out_topic.publish(&node, delivery, &[("d_t", settings.d_t.to_string())])?;
    let publisher = output.publisher(settings.stall_timeout)?;
    if delivery == Delivery::Lossless && settings.min_subscribers > 0 {
        tracing::info!(
            "lossless: waiting for {} subscriber(s) on {}",
            settings.min_subscribers,
            out_topic.name()
        );
        match output.wait_for_subscribers(&node, settings.min_subscribers, settings.connect_timeout)
        {
            Err(BusError::Interrupted) => return Ok(Report::default()),
            other => other?,
        }
        publisher.update_connections()?;
    }
    let sub = input.subscriber()?;
    tracing::info!(
        d_t = settings.d_t,
        delivery = delivery.name(),
        "downsampling {} into {}",
        topic::sensors().name(),
        out_topic.name()
    );
    // Both callbacks need the counts: the tick reads what the messages update.
    let state = std::cell::RefCell::new((ds, 0u64));
    let log = || {
        let (ds, blocks) = &*state.borrow();
        let g = sub.gaps();
        tracing::info!(
            raw = g.received,
            blocks,
            gaps = g.gaps,
            missing = g.missing,
            dropped_blocks = ds.dropped().blocks,
            "counts"
        );
    };
    bus::consume(
        &sub,
        settings.report_interval,
        |frame, event| {
            match event {
                SeqEvent::InOrder => {}
                SeqEvent::Gap { missing } => tracing::warn!(
                    missing,
                    seq = frame.seq,
                    "gap: raw frames lost before this one; their block is dropped"
                ),
                SeqEvent::Restart => {
                    tracing::warn!(
                        seq = frame.seq,
                        "raw seq restarted: the publisher restarted"
                    )
                }
            }
            let (ds, blocks) = &mut *state.borrow_mut();
            if let Some(block) = ds.push(frame) {
                publisher.send(&block.frame)?;
                *blocks += 1;
            }
            Ok::<(), ServiceError>(())
        },
        || {
            log();
            Ok(())
        },
    )?;
    log();
    let (ds, blocks) = state.into_inner();
    let report = Report {
        input: sub.gaps(),
        blocks,
        dropped: ds.dropped(),
    };
    Ok(report)
}

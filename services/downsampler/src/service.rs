//! The live downsampler (binary `downsampler`): `echoloc/sensors` in, one block mean every d_t raw
//! frames out on `echoloc/sensors/ds<d_t>`, with [`crate::BlockMean`], the trainer's code.
//!
//! The output topic takes the input's delivery mode (lossless input, lossless output) and
//! carries the attribute `d_t` and its input's `world` and `robot`, which inference services
//! check against their model, and `sensors_stream`, which run's frames these are. Raw-frame
//! gaps are logged as they happen; a block that lost a frame is not published (the reservoir
//! then sees a gap in the block `seq`), and the totals are in the [`Report`].
//!
//! A restarted downsampler resumes: its progress record ([`echoloc_schemas::progress`]) holds the
//! partial block and the raw frame it was working on, the topic's history holds what its
//! predecessor had not taken, so the blocks it publishes are the ones an uninterrupted run
//! would have, and none twice.

use crate::{BlockMean, Dropped};
use echoloc_schemas::bus::{
    self, BusError, Delivery, GapCounter, PublisherOptions, SeqEvent, Stream, SubscribeFrom,
};
use echoloc_schemas::progress::{
    self, Direction, Phase, Progress, ProgressError, StageCheckpoint, StateReader, StateWriter,
};
use echoloc_schemas::{topic, SensorFrame};
use std::time::Duration;

/// Errors of the downsampler service.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
    /// The progress record cannot be used (another instance runs).
    #[error(transparent)]
    Progress(#[from] ProgressError),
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
    /// The service's name (its progress record's).
    pub name: String,
    /// How long to wait for `echoloc/sensors` to appear (and, lossless, for subscribers).
    pub connect_timeout: Duration,
    /// Lossless: how long a send may wait for a full or missing subscriber.
    pub stall_timeout: Duration,
    /// Lossless: subscribers the output must have before the first raw frame is consumed,
    /// and keeps having (a restarting one is waited for).
    pub min_subscribers: usize,
    /// How often to log the counts.
    pub report_interval: Duration,
}

impl Settings {
    /// Defaults: name `downsampler-ds<d_t>` (or `ECHOLOC_SERVICE`), connect timeout 30 s, stall
    /// timeout 30 s, 1 subscriber, a report every 10 s.
    pub fn new(d_t: u32) -> Settings {
        Settings {
            d_t,
            iox_prefix: None,
            name: progress::service_name(&format!("downsampler-ds{d_t}")),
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
    /// Whether it resumed a predecessor that did not end cleanly.
    pub resumed: bool,
}

/// The first block a raw stream starting at `first_seq` can complete.
fn first_block(first_seq: u64, d_t: u32) -> u64 {
    let b = echoloc_schemas::blocks::block_of(first_seq, d_t);
    if echoloc_schemas::blocks::starts_block(first_seq, d_t) {
        b
    } else {
        b + 1
    }
}

/// Runs until SIGINT/SIGTERM (after publishing what the queued raw frames complete).
pub fn run(settings: &Settings) -> Result<Report, ServiceError> {
    let d_t = settings.d_t;
    let mut ds = BlockMean::new(d_t).map_err(|e| ServiceError::Setting {
        field: "d-t",
        message: e.to_string(),
    })?;
    let config = bus::config(settings.iox_prefix.as_deref())?;
    let node = bus::node(&config, &format!("downsampler-ds{d_t}"))?;
    let fingerprint = echoloc_schemas::shm::fnv1a(format!("downsampler d_t={d_t}").as_bytes());
    let (mut record, saved) = Progress::open(&config, &settings.name, fingerprint)?;
    record.set_phase(Phase::WaitingForInput);
    let input = match topic::sensors().open_when_created(&node, settings.connect_timeout) {
        Err(BusError::Interrupted) => return Ok(Report::default()),
        other => other?,
    };
    let in_stream = input.stream().unwrap_or(Stream {
        id: 0,
        first_seq: 0,
    });
    // Resume only the stream the input still carries (after a whole new run: start afresh).
    let resume = saved
        .as_deref()
        .and_then(StageCheckpoint::<SensorFrame>::decode)
        .filter(|c| c.input == in_stream.id)
        .and_then(|c| {
            let state = BlockMean::restore(d_t, &mut StateReader::new(&c.state))?;
            Some((c, state))
        });
    let delivery = input.delivery();
    let out_topic = topic::downsampled(d_t);
    let out_stream = resume.as_ref().map_or_else(
        || Stream::new(first_block(in_stream.first_seq, d_t)),
        |(c, _)| c.output,
    );
    // The world and the robot travel on, for inference services to check their model against.
    let mut attrs = vec![
        ("d_t", d_t.to_string()),
        // Which run's frames these are: teaching labels must be for the same run.
        (
            topic::SENSORS_STREAM,
            topic::sensors_stream_value(in_stream.id),
        ),
    ];
    for key in ["world", "robot"] {
        if let Some(value) = input.attribute(key) {
            attrs.push((key, value));
        }
    }
    let output = out_topic.publish(&node, delivery, &attrs, out_stream)?;
    let wanted = match delivery {
        Delivery::Lossless => settings.min_subscribers,
        Delivery::Live => 0,
    };
    let publisher = output.publisher(
        PublisherOptions::new(settings.stall_timeout)
            .min_subscribers(wanted)
            .retain_as(&settings.name),
    )?;
    let in_port = record.register(Direction::Input, topic::sensors().name(), in_stream.id);
    let out_port = record.register(Direction::Output, out_topic.name(), out_stream.id);
    record.wanted(out_port, wanted);
    if delivery == Delivery::Lossless && settings.min_subscribers > 0 {
        tracing::info!(
            "lossless: waiting for {} subscriber(s) on {}",
            settings.min_subscribers,
            out_topic.name()
        );
        record.set_phase(Phase::WaitingForSubscribers);
        match publisher.wait_for_subscribers(
            &node,
            settings.min_subscribers,
            settings.connect_timeout,
        ) {
            Err(BusError::Interrupted) => return Ok(Report::default()),
            other => other?,
        }
    }
    // What the predecessor sent and a consumer had not taken, before anything new.
    publisher.resend_retained()?;
    let mut report = Report::default();
    let mut pending = None;
    let from = match resume {
        Some((c, state)) => {
            ds = state;
            report.resumed = true;
            pending = c.pending;
            tracing::info!(
                done = ?c.done,
                pending = ?c.pending.map(|p| p.seq),
                "resuming the predecessor's {} and partial block",
                c.output
            );
            c.resume_after()
                .map_or(SubscribeFrom::Start, SubscribeFrom::After)
        }
        None => SubscribeFrom::Start,
    };
    let mut sub = input.subscriber(from)?;
    tracing::info!(
        d_t,
        delivery = delivery.name(),
        "downsampling {} into {}",
        topic::sensors().name(),
        out_topic.name()
    );
    record.set_phase(Phase::Running);
    // The messages and the tick share the stage: one RefCell, borrowed by one at a time.
    struct Stage {
        ds: BlockMean,
        record: Progress,
        blocks: u64,
        done: Option<u64>,
        buf: StateWriter,
        state: StateWriter,
    }
    impl Stage {
        /// Commits the state, the last frame finished and the frame taken (if any).
        fn checkpoint(&mut self, input: u64, output: Stream, taken: Option<&SensorFrame>) {
            self.ds.save(self.state.clear());
            StageCheckpoint::encode_parts(
                &mut self.buf,
                input,
                output,
                self.done,
                taken,
                self.state.as_slice(),
            );
            self.record.commit(self.buf.as_slice());
        }
    }
    let stage = std::cell::RefCell::new(Stage {
        ds,
        record,
        blocks: 0,
        done: from_done(from),
        buf: StateWriter::new(),
        state: StateWriter::new(),
    });
    let on_frame = |frame: &SensorFrame, event: SeqEvent| {
        let s = &mut *stage.borrow_mut();
        if let SeqEvent::Gap { missing } = event {
            tracing::warn!(
                missing,
                seq = frame.seq,
                "gap: raw frames lost before this one; their block is dropped"
            );
        }
        s.record.count(in_port, frame.seq, frame.stamp_ns);
        // Taken off the queue: from here until it is done only the checkpoint holds it.
        s.checkpoint(in_stream.id, out_stream, Some(frame));
        if let Some(block) = s.ds.push(frame) {
            publisher.send(&block.frame)?;
            s.record
                .count(out_port, block.frame.seq, block.frame.stamp_ns);
            s.blocks += 1;
        }
        s.done = Some(frame.seq);
        s.checkpoint(in_stream.id, out_stream, None);
        Ok::<(), ServiceError>(())
    };
    if let Some(p) = pending {
        // The frame the predecessor had taken but not finished.
        on_frame(&p, SeqEvent::InOrder)?;
    }
    let log = |stage: &Stage, g: &GapCounter| {
        stage.record.gaps(in_port, g);
        tracing::info!(
            raw = g.received,
            blocks = stage.blocks,
            gaps = g.gaps,
            missing = g.missing,
            duplicates = g.duplicates,
            dropped_blocks = stage.ds.dropped().blocks,
            "counts"
        );
    };
    let mut last_report = std::time::Instant::now();
    bus::consume(&node, &mut sub, Duration::from_secs(1), on_frame, |g| {
        let s = stage.borrow();
        s.record.heartbeat();
        s.record.gaps(in_port, g);
        if last_report.elapsed() >= settings.report_interval {
            log(&s, g);
            last_report = std::time::Instant::now();
        }
        Ok(())
    })?;
    let mut s = stage.into_inner();
    let g = sub.gaps();
    log(&s, &g);
    s.record.close(Phase::Stopped);
    report.input = g;
    report.blocks = s.blocks;
    report.dropped = s.ds.dropped();
    Ok(report)
}

/// The last input finished before a subscription that starts `from`.
fn from_done(from: SubscribeFrom) -> Option<u64> {
    match from {
        SubscribeFrom::After(s) => Some(s),
        SubscribeFrom::Start | SubscribeFrom::Observe | SubscribeFrom::StartWithHistory => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_block_is_the_first_complete_one() {
        assert_eq!(first_block(0, 10), 0);
        assert_eq!(first_block(1, 10), 1);
        assert_eq!(first_block(10, 10), 1);
        assert_eq!(first_block(11, 10), 2);
    }
}

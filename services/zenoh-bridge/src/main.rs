//! `zenoh-bridge`: parses flags, runs one direction, prints its counts.

use clap::{Args, Parser, Subcommand};
use echoloc_zenoh_bridge::{export, import, Auth, Common, Link};
use std::process::ExitCode;

/// Carries a robot's raw stream (`echoloc/sensors` and `echoloc/truth`) between machines over
/// Zenoh: `export` on the robot's machine, `import` where the inference runs. Keys are
/// `echoloc/<robot id>/sensors` and `…/truth`, payloads the CDR bytes a recording holds, with
/// `seq` and stamps kept, so every consumer counts gaps end to end; lossless is lossless across
/// the link. Stops on Ctrl-C or SIGTERM.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    direction: Direction,
}

#[derive(Subcommand, Debug)]
enum Direction {
    /// The local robot's stream onto Zenoh (or, with --prediction, its predictions).
    Export {
        #[command(flatten)]
        common: CommonArgs,
        /// Carry `echoloc/sensors` only (a hardware robot's run has no truth).
        #[arg(long, conflicts_with = "prediction")]
        no_truth: bool,
        /// Carry the predictions of TASK (events, locations, rooms; repeatable) from this
        /// machine's reservoir services onto `echoloc/<robot id>/prediction/<task>`, instead
        /// of the raw stream, with each task's accuracy against the run's truth on
        /// `…/accuracy/<task>` and the run's health on `…/health` (JSON, every second).
        #[arg(long)]
        prediction: Vec<echoloc_schemas::Task>,
    },
    /// A remote robot's stream onto the local prefix (as its source), or, with --prediction,
    /// its predictions.
    Import {
        #[command(flatten)]
        common: CommonArgs,
        /// Lossless: consumers of `echoloc/truth` the local graph declares (default: 1 if
        /// --min-subscribers is above 0, else 0).
        #[arg(long, conflicts_with = "prediction")]
        min_truth_subscribers: Option<usize>,
        /// The remote run has no truth (a hardware robot's): refuse one that has.
        #[arg(long, conflicts_with = "prediction")]
        no_truth: bool,
        /// Import the predictions of TASK (repeatable) that another machine exports
        /// (`export --prediction`) onto `echoloc/prediction/<task>` of this prefix, instead of
        /// a raw stream.
        #[arg(long)]
        prediction: Vec<echoloc_schemas::Task>,
    },
}

#[derive(Args, Debug)]
struct CommonArgs {
    /// The robot's id in the keys (`echoloc/<robot id>/…`): lowercase letters, digits, '-';
    /// unique among the robots on the network.
    #[arg(long)]
    robot_id: String,
    /// Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (port 0: a free one, logged as
    /// "listening on"); repeatable. Without it the bridge listens nowhere. Beyond loopback it
    /// needs --auth with a users-file.
    #[arg(long)]
    listen: Vec<String>,
    /// Zenoh endpoint of a peer to connect to, e.g. tcp/127.0.0.1:7447 (repeatable). Beyond
    /// loopback it needs --auth with this side's user and password-file.
    #[arg(long)]
    connect: Vec<String>,
    /// A zenohd router to go through (client mode), e.g. tcp/10.0.0.1:7447; without it the
    /// bridges are peers.
    #[arg(long)]
    router: Option<String>,
    /// Find peers on the LAN by multicast scouting (off unless given: the sides meet only
    /// through --listen/--connect/--router); needs --auth with a users-file, a user and a
    /// password-file.
    #[arg(long)]
    multicast: bool,
    /// How this side and its peers authenticate (Zenoh's user/password authentication): a
    /// TOML file with `user` and `password-file` (this side's name and password, proven to
    /// the peers it connects to) and `users-file` (user:password lines: the peers allowed to
    /// connect to it), paths relative to the file. Needed beyond loopback; `deploy/zenoh-auth`
    /// makes a pair.
    #[arg(long)]
    auth: Option<std::path::PathBuf>,
    #[command(flatten)]
    stage: echoloc_cli::StageArgs,
}

impl CommonArgs {
    fn common(&self) -> anyhow::Result<Common> {
        Ok(Common {
            robot_id: self.robot_id.clone(),
            iox_prefix: self.stage.iox_prefix.clone(),
            link: Link {
                listen: self.listen.clone(),
                connect: self.connect.clone(),
                router: self.router.clone(),
                multicast: self.multicast,
                auth: match &self.auth {
                    Some(file) => Auth::load(file)?,
                    None => Auth::default(),
                },
            },
            connect_timeout: self.stage.connect_timeout()?,
            stall_timeout: self.stage.stall_timeout()?,
        })
    }
}

fn main() -> ExitCode {
    echoloc_cli::main("zenoh-bridge", run)
}

fn counts(c: &echoloc_zenoh_bridge::Carriage) -> String {
    format!(
        "{} messages ({} gaps, {} missing, {} refused)",
        c.messages, c.gaps, c.missing, c.refused
    )
}

fn tasks(report: &echoloc_zenoh_bridge::predictions::Report) -> String {
    report
        .tasks
        .iter()
        .map(|(t, c)| format!("{t} {}", counts(c)))
        .collect::<Vec<_>>()
        .join(", ")
}

fn run() -> anyhow::Result<()> {
    match Cli::parse().direction {
        Direction::Export {
            common, prediction, ..
        } if !prediction.is_empty() => {
            let settings = echoloc_zenoh_bridge::predictions::ExportSettings {
                common: common.common()?,
                tasks: prediction,
                name: echoloc_schemas::progress::service_name("zenoh-export"),
            };
            let r = echoloc_zenoh_bridge::predictions::export(&settings)?;
            echoloc_cli::say!(
                "zenoh-bridge export {} predictions: {}; {} unacknowledged",
                settings.common.robot_id,
                tasks(&r),
                r.left
            );
        }
        Direction::Import {
            common, prediction, ..
        } if !prediction.is_empty() => {
            let min = common.stage.min_subscribers;
            let settings = echoloc_zenoh_bridge::predictions::ImportSettings {
                common: common.common()?,
                tasks: prediction,
                min_subscribers: min,
            };
            let r = echoloc_zenoh_bridge::predictions::import(&settings)?;
            echoloc_cli::say!(
                "zenoh-bridge import {} predictions: {}; {} dropped by the queue",
                settings.common.robot_id,
                tasks(&r),
                r.left
            );
        }
        Direction::Export {
            common, no_truth, ..
        } => {
            let settings = export::ExportSettings {
                common: common.common()?,
                truth: !no_truth,
                name: echoloc_schemas::progress::service_name("zenoh-export"),
            };
            let r = export::run(&settings)?;
            echoloc_cli::say!(
                "zenoh-bridge export {}: sensors {}, truth {}, {} unacknowledged",
                settings.common.robot_id,
                counts(&r.sensors),
                counts(&r.truth),
                r.unacknowledged
            );
        }
        Direction::Import {
            common,
            min_truth_subscribers,
            no_truth,
            ..
        } => {
            let min = common.stage.min_subscribers;
            let settings = import::ImportSettings {
                common: common.common()?,
                min_subscribers: min,
                min_truth_subscribers: min_truth_subscribers.unwrap_or(min.min(1)),
                truth: !no_truth,
            };
            let r = import::run(&settings)?;
            echoloc_cli::say!(
                "zenoh-bridge import {}: sensors {}, truth {}, {} dropped by the queue",
                settings.common.robot_id,
                counts(&r.sensors),
                counts(&r.truth),
                r.dropped
            );
        }
    }
    Ok(())
}

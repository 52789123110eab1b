//! Physics figures (prints, asserts nothing): raw MuJoCo steps per second on the p2 world with
//! the wheels driven, and complete simulator frames per second (16 steps, a forward pass, the
//! controller, the IR model and the labels), with the real-time factor.
//!
//!     cargo bench -p echoloc-sim --bench physics

use echoloc_mujoco::{Data, Model};
use echoloc_schemas::FrameSource;
use echoloc_sim::{RawConfig, Settings};
use std::sync::Arc;
use std::time::Instant;

fn main() {
    let dir = echoloc_sim::default_worlds_dir();
    for world in ["p1", "p2"] {
        let model = Arc::new(Model::from_file(dir.join(format!("{world}.xml"))).unwrap());
        let mut data = Data::new(&model).unwrap();
        let (l, r) = (
            model.actuator("left_motor").unwrap(),
            model.actuator("right_motor").unwrap(),
        );
        data.ctrl_mut()[l.0] = 1.0;
        data.ctrl_mut()[r.0] = 1.1;
        let steps = 200_000;
        let t = Instant::now();
        for _ in 0..steps {
            data.step();
        }
        let dt = t.elapsed().as_secs_f64();
        println!(
            "{world}: mj_step alone: {steps} steps in {dt:.2} s = {:.0} steps/s ({:.0}x real time at {} ms/step)",
            steps as f64 / dt,
            steps as f64 * model.timestep() / dt,
            model.timestep() * 1e3
        );

        let settings = Settings::from_raw(RawConfig {
            world: Some(world.into()),
            frames: Some(20_000),
            ..Default::default()
        })
        .unwrap();
        let mut sim = echoloc_sim::sim::Simulation::new(settings.sim).unwrap();
        let t = Instant::now();
        let mut n = 0u64;
        while let Some(f) = sim.next().unwrap() {
            std::hint::black_box(f);
            n += 1;
        }
        let dt = t.elapsed().as_secs_f64();
        println!(
            "{world}: full frames: {n} frames in {dt:.2} s = {:.0} frames/s, {:.0} steps/s, {:.0}x real time (32 ms frames)",
            n as f64 / dt,
            sim.physics_steps() as f64 / dt,
            n as f64 * 0.032 / dt
        );
    }
}

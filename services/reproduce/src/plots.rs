//! The reproduction's own figures: the paper's Fig. 5 (performance over d_t and reservoir
//! size) and Fig. 11 (kidnappings). The per-task figures are the trainer's
//! ([`echoloc_trainer::plots`]), drawn the same way.

use echoloc_trainer::plots::{draw_floor_plan, extent, floor_plan, font, plot_err};
use echoloc_trainer::TrainError;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

/// The paper's Fig. 5: test performance (%) over the downsampling factor d_t, one line per
/// reservoir size, with ±1 std bars. `points` are (n_r, d_t, mean, std), fractions.
pub fn sweep(
    path: &Path,
    title: &str,
    points: &[(usize, u32, f64, f64)],
) -> Result<PathBuf, TrainError> {
    font()?;
    let root = BitMapBackend::new(path, (1000, 620)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let d_max = points.iter().map(|p| p.1).max().unwrap_or(1) as f64;
    let lo = points
        .iter()
        .map(|p| 100.0 * (p.2 - p.3))
        .fold(100.0f64, f64::min);
    let y0 = (lo / 5.0).floor() * 5.0;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(14)
        .x_label_area_size(44)
        .y_label_area_size(56)
        .build_cartesian_2d(0.0..d_max * 1.05 + 1.0, y0.min(95.0)..100.0)
        .map_err(|e| plot_err(path, e))?;
    chart
        .configure_mesh()
        .x_desc("downsampling factor d_t (raw frames per reservoir step)")
        .y_desc("test performance (%)")
        .label_style(("sans-serif", 15))
        .draw()
        .map_err(|e| plot_err(path, e))?;
    let mut sizes: Vec<usize> = points.iter().map(|p| p.0).collect();
    sizes.sort_unstable();
    sizes.dedup();
    let colours = [RGBColor(200, 60, 40), RGBColor(40, 110, 200), BLACK];
    for (i, n) in sizes.iter().enumerate() {
        let colour = colours[i % colours.len()];
        let mut line: Vec<(f64, f64, f64)> = points
            .iter()
            .filter(|p| p.0 == *n)
            .map(|p| (p.1 as f64, 100.0 * p.2, 100.0 * p.3))
            .collect();
        line.sort_by(|a, b| a.0.total_cmp(&b.0));
        chart
            .draw_series(LineSeries::new(
                line.iter().map(|(x, y, _)| (*x, *y)),
                colour.stroke_width(2),
            ))
            .map_err(|e| plot_err(path, e))?
            .label(format!("n_r = {n}"))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
            });
        chart
            .draw_series(line.iter().map(|(x, y, sd)| {
                PathElement::new(vec![(*x, y - sd), (*x, y + sd)], colour.stroke_width(1))
            }))
            .map_err(|e| plot_err(path, e))?;
        chart
            .draw_series(
                line.iter()
                    .map(|(x, y, _)| Circle::new((*x, *y), 3, colour.filled())),
            )
            .map_err(|e| plot_err(path, e))?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .draw()
        .map_err(|e| plot_err(path, e))?;
    root.present().map_err(|e| plot_err(path, e))?;
    Ok(path.to_path_buf())
}

/// The paper's Fig. 11: per kidnapping, the true (grey) and predicted (black) location over raw
/// frames around it, mispredictions circled, the kidnapping a red line and the recovery a
/// green one. `panels` are (kidnap frame index, recovery frame index if any); `truth` and
/// `predicted` are per raw frame (−2: no prediction yet).
pub fn kidnappings(
    path: &Path,
    truth: &[i32],
    predicted: &[i32],
    panels: &[(usize, Option<usize>)],
    before: usize,
    after: usize,
    classes: usize,
) -> Result<PathBuf, TrainError> {
    font()?;
    let rows = panels.len().max(1);
    let root = BitMapBackend::new(path, (1200, 300 * rows as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let areas = root.split_evenly((rows, 1));
    let grey = RGBColor(150, 150, 150);
    for (area, (k, rec)) in areas.iter().zip(panels) {
        let lo = k.saturating_sub(before);
        let hi = (k + after).min(truth.len());
        let mut chart = ChartBuilder::on(area)
            .caption(
                format!(
                    "kidnapped at frame {k}: {}",
                    rec.map_or(
                        "not right again within the window".to_string(),
                        |r| format!("right again after {} frames", r - k)
                    )
                ),
                ("sans-serif", 18),
            )
            .margin(10)
            .x_label_area_size(34)
            .y_label_area_size(50)
            .build_cartesian_2d(lo as f64..hi as f64, 0.0..classes as f64 + 1.0)
            .map_err(|e| plot_err(path, e))?;
        chart
            .configure_mesh()
            .x_desc("raw frame")
            .y_desc("location")
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| format!("{v:.0}"))
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(|e| plot_err(path, e))?;
        let y = |c: i32| (c + 1) as f64;
        chart
            .draw_series(LineSeries::new(
                (lo..hi).map(|i| (i as f64, y(truth[i]))),
                grey.stroke_width(3),
            ))
            .map_err(|e| plot_err(path, e))?;
        let shown = (lo..hi).step_by(5).filter(|i| predicted[*i] >= 0);
        chart
            .draw_series(
                shown
                    .clone()
                    .map(|i| Circle::new((i as f64, y(predicted[i])), 1, BLACK.filled())),
            )
            .map_err(|e| plot_err(path, e))?;
        chart
            .draw_series(
                shown
                    .filter(|i| predicted[*i] != truth[*i])
                    .map(|i| Circle::new((i as f64, y(predicted[i])), 4, RED.stroke_width(1))),
            )
            .map_err(|e| plot_err(path, e))?;
        let vline = |x: usize, c: RGBColor| {
            PathElement::new(
                vec![(x as f64, 0.0), (x as f64, classes as f64 + 1.0)],
                c.stroke_width(2),
            )
        };
        chart
            .draw_series(std::iter::once(vline(*k, RED)))
            .map_err(|e| plot_err(path, e))?;
        if let Some(r) = rec {
            chart
                .draw_series(std::iter::once(vline(*r, RGBColor(30, 150, 60))))
                .map_err(|e| plot_err(path, e))?;
        }
    }
    root.present().map_err(|e| plot_err(path, e))?;
    Ok(path.to_path_buf())
}

/// The map the reservoir holds ([`crate::map`]) over the world: its walls and obstacles, the
/// rooms' outlines, and at each point of the last fold a bar per range sensor, in the robot's
/// order: filled, what the backwards system expected there from the forward system's belief;
/// outlined, what the robot measured. Bar heights are the reading over `full_scale` (proximity 1, or the sensor range).
pub fn held_map(
    path: &Path,
    title: &str,
    world: &echoloc_world::World,
    map: &crate::map::HeldMap,
    full_scale: f64,
) -> Result<PathBuf, TrainError> {
    font()?;
    let plan = floor_plan(world, path);
    let corners = world
        .rooms
        .iter()
        .flat_map(|r| r.polygon.iter().copied())
        .chain(world.points.iter().map(|p| [p.x, p.y]));
    let (x0, x1, y0, y1) = extent(&plan, corners);
    // A group of bars is as wide as 0.7 of the closest two points' spacing.
    let mut spacing = f64::MAX;
    for (i, a) in world.points.iter().enumerate() {
        for b in &world.points[i + 1..] {
            spacing = spacing.min((a.x - b.x).hypot(a.y - b.y));
        }
    }
    if !spacing.is_finite() || spacing == f64::MAX {
        spacing = 0.1 * (x1 - x0).max(y1 - y0);
    }
    let group = 0.7 * spacing;
    let bar = group / map.sensors.len().max(1) as f64;
    let height = 0.6 * spacing;
    let pad = 0.05 * (x1 - x0).max(y1 - y0);
    let (x0, x1, y0, y1) = (x0 - pad, x1 + pad, y0 - pad, y1 + pad + height);
    let side = 1000;
    let aspect = (y1 - y0) / (x1 - x0);
    let root =
        BitMapBackend::new(path, (side, (side as f64 * aspect) as u32 + 80)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(x0..x1, y0..y1)
        .map_err(|e| plot_err(path, e))?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| plot_err(path, e))?;
    draw_floor_plan(&mut chart, &plan, path)?;
    let grey = RGBColor(150, 150, 150);
    for room in &world.rooms {
        let mut outline: Vec<(f64, f64)> = room.polygon.iter().map(|[x, y]| (*x, *y)).collect();
        if let Some(first) = outline.first().copied() {
            outline.push(first);
        }
        chart
            .draw_series(std::iter::once(PathElement::new(
                outline,
                grey.stroke_width(1),
            )))
            .map_err(|e| plot_err(path, e))?;
    }
    let blue = RGBColor(40, 90, 200);
    let scale = |v: f64| height * (v / full_scale).clamp(0.0, 1.0);
    for (p, at) in world.points.iter().zip(&map.points) {
        chart
            .draw_series(std::iter::once(Circle::new((p.x, p.y), 3, BLACK.filled())))
            .map_err(|e| plot_err(path, e))?;
        chart
            .draw_series(std::iter::once(Text::new(
                p.name.clone(),
                (p.x - group / 2.0, p.y - 0.02 * spacing),
                ("sans-serif", 13),
            )))
            .map_err(|e| plot_err(path, e))?;
        if at.blocks == 0 {
            continue;
        }
        for (i, (e, m)) in at.expected.iter().zip(&at.measured).enumerate() {
            let left = p.x - group / 2.0 + i as f64 * bar;
            let right = left + 0.85 * bar;
            chart
                .draw_series([
                    Rectangle::new([(left, p.y), (right, p.y + scale(*e))], blue.filled()),
                    Rectangle::new(
                        [(left, p.y), (right, p.y + scale(*m))],
                        BLACK.stroke_width(1),
                    ),
                ])
                .map_err(|e| plot_err(path, e))?;
        }
    }
    root.present().map_err(|e| plot_err(path, e))?;
    Ok(path.to_path_buf())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sweep_and_kidnapping_plots_are_pngs() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.png");
        let points = [
            (200, 5, 0.9, 0.01),
            (200, 15, 0.93, 0.01),
            (800, 5, 0.92, 0.005),
        ];
        sweep(&p, "sweep", &points).unwrap();
        assert_eq!(&std::fs::read(&p).unwrap()[1..4], b"PNG");
        let truth: Vec<i32> = (0..3000).map(|i| (i / 200) % 30).collect();
        let mut pred = truth.clone();
        pred[..10].fill(-2);
        pred[1000..1300].fill(7);
        let k = dir.path().join("k.png");
        kidnappings(
            &k,
            &truth,
            &pred,
            &[(1000, Some(1300)), (2000, None)],
            300,
            900,
            30,
        )
        .unwrap();
        assert_eq!(&std::fs::read(&k).unwrap()[1..4], b"PNG");
    }

    #[test]
    fn the_held_map_is_drawn_over_the_world() {
        let world = echoloc_world::load_reference("p2").unwrap();
        let points = world
            .points
            .iter()
            .enumerate()
            .map(|(i, p)| crate::map::PointSensing {
                name: p.name.clone(),
                blocks: if i == 3 { 0 } else { 10 },
                expected: if i == 3 { vec![] } else { vec![0.2; 8] },
                expected_from_truth: if i == 3 { vec![] } else { vec![0.3; 8] },
                measured: if i == 3 { vec![] } else { vec![0.25; 8] },
            })
            .collect();
        let map = crate::map::HeldMap {
            sensors: (0..8).map(|i| format!("ps{i}")).collect(),
            train_blocks: 3400,
            test_blocks: 570,
            lambda: 1.0,
            belief_right: 0.8,
            r2_blocks: 0.5,
            r2_blocks_from_truth: 0.6,
            r2_points: 0.7,
            points,
        };
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.png");
        held_map(&p, "map", &world, &map, 1.0).unwrap();
        assert_eq!(&std::fs::read(&p).unwrap()[1..4], b"PNG");
    }
}

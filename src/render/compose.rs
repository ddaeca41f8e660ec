//! Lays a scene and its forecasts out as shapes in pixel coordinates, bottom layer first: drivable
//! areas, crosswalks, centerlines, road edges, lane marks, histories, ground truth, forecasts, the
//! agents themselves, then the scale bar, the title and the legend.

use std::collections::HashMap;

use super::style::{self, Color, MarkLines, Paint};
use super::view::{View, Window};
use super::{text, Picture, RenderError, SceneForecasts, Shape, Stroke};
use crate::forecast::Forecast;
use crate::scene::{Agent, AgentCategory, AgentType, ElementKind, Map, Point, Scene};

/// What a picture shows and how large it is.
#[derive(Clone, Debug, PartialEq)]
pub struct Options {
    /// Width in pixels. A window around an agent is square; the whole scene keeps its aspect.
    pub width: u32,
    pub window: Window,
    /// Lines printed under the title (e.g. the metric that picked the scene).
    pub notes: Vec<String>,
}

impl Options {
    pub const MIN_WIDTH: u32 = 64;
    pub const MAX_WIDTH: u32 = 8192;
}

impl Default for Options {
    fn default() -> Self {
        Options {
            width: 1024,
            window: Window::default(),
            notes: Vec::new(),
        }
    }
}

/// Lays out `scene` with `forecasts` (by agent id, global frame). Fails on a forecast of an agent the
/// scene lacks or with non-finite numbers, on a window agent the scene lacks, and on a bad size.
pub fn compose(
    scene: &Scene,
    forecasts: &SceneForecasts,
    options: &Options,
) -> Result<Picture, RenderError> {
    if !(Options::MIN_WIDTH..=Options::MAX_WIDTH).contains(&options.width) {
        return Err(RenderError::Size {
            width: options.width,
        });
    }
    check_forecasts(scene, forecasts)?;
    let view = choose_view(scene, forecasts, options)?;
    let mut l = Layout {
        view,
        shapes: Vec::new(),
    };
    l.map(&scene.map);
    l.histories(scene);
    let truths = l.truths(scene, forecasts);
    l.forecasts(scene, forecasts);
    l.agents(scene);
    l.scale_bar();
    l.title(scene, forecasts, &options.notes);
    l.legend(scene, forecasts, truths);
    Ok(Picture {
        view,
        background: style::BACKGROUND,
        shapes: l.shapes,
    })
}

fn check_forecasts(scene: &Scene, forecasts: &SceneForecasts) -> Result<(), RenderError> {
    for (id, f) in forecasts {
        let fail = |problem: String| {
            Err(RenderError::Forecast {
                agent: id.clone(),
                problem,
            })
        };
        if !scene.agents.iter().any(|a| &a.id == id) {
            return fail("the scene has no such agent".into());
        }
        if f.modes.is_empty() {
            return fail("no trajectories (need at least one)".into());
        }
        for (m, t) in f.modes.iter().map(|m| &m.positions).enumerate() {
            if t.is_empty() {
                return fail(format!("mode {m} has no positions"));
            }
            if let Some(i) = t
                .iter()
                .position(|p| !(p[0].is_finite() && p[1].is_finite()))
            {
                return fail(format!("mode {m} position {i} is not finite"));
            }
        }
        if let Some(m) = f.probabilities().position(|p| !p.is_finite()) {
            return fail(format!("mode {m}'s probability is not finite"));
        }
    }
    Ok(())
}

/// Where an agent is now: its current state, else its last observed one.
fn position(a: &Agent) -> Option<[f64; 2]> {
    a.history
        .iter()
        .rev()
        .find(|s| s.observed)
        .map(|s| [s.x, s.y])
}

fn choose_view(
    scene: &Scene,
    forecasts: &SceneForecasts,
    options: &Options,
) -> Result<View, RenderError> {
    let Window::Around { agent, size_m } = &options.window else {
        return Ok(whole(scene, forecasts, options.width));
    };
    if !(size_m.is_finite() && *size_m >= 1.0) {
        return Err(RenderError::Window(*size_m));
    }
    let id = agent
        .clone()
        .or_else(|| scene.focal().map(|a| a.id.clone()))
        .or_else(|| forecasts.keys().min().cloned());
    let Some(id) = id else {
        return Ok(whole(scene, forecasts, options.width));
    };
    let a = scene
        .agents
        .iter()
        .find(|a| a.id == id)
        .ok_or_else(|| RenderError::UnknownAgent(id.clone()))?;
    let center = position(a).ok_or(RenderError::NotObserved(id))?;
    Ok(View::square(center, *size_m, options.width))
}

/// A view of everything: map, tracks and forecasts, with a margin.
fn whole(scene: &Scene, forecasts: &SceneForecasts, width: u32) -> View {
    let mut min = [f64::INFINITY; 2];
    let mut max = [f64::NEG_INFINITY; 2];
    let mut add = |x: f64, y: f64| {
        if x.is_finite() && y.is_finite() {
            min = [min[0].min(x), min[1].min(y)];
            max = [max[0].max(x), max[1].max(y)];
        }
    };
    for e in &scene.map.elements {
        for p in &e.points {
            add(p.x, p.y);
        }
        if let ElementKind::Crosswalk { edge2 } = &e.kind {
            for p in edge2 {
                add(p.x, p.y);
            }
        }
    }
    for a in &scene.agents {
        for s in a.history.iter().chain(a.future.iter().flatten()) {
            if s.observed {
                add(s.x, s.y);
            }
        }
    }
    for f in forecasts.values() {
        for p in f.modes.iter().flat_map(|m| &m.positions) {
            add(p[0], p[1]);
        }
    }
    if !min[0].is_finite() {
        (min, max) = ([0.0, 0.0], [1.0, 1.0]);
    }
    let pad = 5.0 + 0.05 * (max[0] - min[0]).max(max[1] - min[1]);
    View::fit(
        [min[0] - pad, min[1] - pad],
        [max[0] + pad, max[1] + pad],
        width,
    )
}

/// The polyline `points` moved `d` metres to its left (negative: right), each vertex along the normal
/// of its neighbours' chord.
fn offset(points: &[[f64; 2]], d: f64) -> Vec<[f64; 2]> {
    let n = points.len();
    (0..n)
        .map(|i| {
            let a = points[i.saturating_sub(1)];
            let b = points[(i + 1).min(n - 1)];
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let len = dx.hypot(dy);
            if len > 0.0 {
                [points[i][0] - dy / len * d, points[i][1] + dx / len * d]
            } else {
                points[i]
            }
        })
        .collect()
}

fn xy(points: &[Point]) -> Vec<[f64; 2]> {
    points.iter().map(|p| [p.x, p.y]).collect()
}

struct Layout {
    view: View,
    shapes: Vec<Shape>,
}

impl Layout {
    fn px(&self, points: &[[f64; 2]]) -> Vec<[f32; 2]> {
        points
            .iter()
            .map(|p| self.view.to_pixel(p[0], p[1]))
            .collect()
    }

    /// Whether any of `points` (pixels) can show: their bounding box overlaps the picture.
    fn visible(&self, points: &[[f32; 2]], margin: f32) -> bool {
        let mut min = [f32::INFINITY; 2];
        let mut max = [f32::NEG_INFINITY; 2];
        for p in points {
            min = [min[0].min(p[0]), min[1].min(p[1])];
            max = [max[0].max(p[0]), max[1].max(p[1])];
        }
        !points.is_empty() && self.view.overlaps(min, max, margin)
    }

    fn line(&mut self, world: &[[f64; 2]], stroke: Stroke) {
        let points = self.px(world);
        if points.len() >= 2 && self.visible(&points, stroke.width) {
            self.shapes.push(Shape::Line { points, stroke });
        }
    }

    fn polygon(&mut self, world: &[[f64; 2]], fill: Color, outline: Option<Stroke>) {
        let points = self.px(world);
        if points.len() >= 3 && self.visible(&points, 2.0) {
            self.shapes.push(Shape::Polygon {
                points,
                fill,
                outline,
            });
        }
    }

    fn disc(&mut self, world: [f64; 2], radius: f32, fill: Color, outline: Option<Stroke>) {
        let center = self.view.to_pixel(world[0], world[1]);
        if self.visible(&[center], radius + 2.0) {
            self.shapes.push(Shape::Disc {
                center,
                radius,
                fill,
                outline,
            });
        }
    }

    fn text(&mut self, at: [f32; 2], text: &str, size: f32, color: Color) {
        self.shapes.push(Shape::Text {
            at,
            text: text.to_string(),
            size,
            color,
        });
    }

    fn rect(&mut self, min: [f32; 2], max: [f32; 2], fill: Color) {
        self.shapes.push(Shape::Polygon {
            points: vec![min, [max[0], min[1]], max, [min[0], max[1]]],
            fill,
            outline: None,
        });
    }

    /// A dash pattern given in metres, in pixels (never below 3 px, so that it stays a pattern).
    fn dash(&self, m: [f64; 2]) -> [f32; 2] {
        m.map(|v| ((v * self.view.px_per_m) as f32).max(3.0))
    }

    fn map(&mut self, map: &Map) {
        // Drivable areas: the road-edge pieces of one area, joined in ring order.
        let mut areas: Vec<(u64, Vec<[f64; 2]>)> = Vec::new();
        for e in &map.elements {
            if let ElementKind::RoadEdge { area_id } = e.kind {
                match areas.iter_mut().find(|(id, _)| *id == area_id) {
                    Some((_, ring)) => ring.extend(xy(&e.points)),
                    None => areas.push((area_id, xy(&e.points))),
                }
            }
        }
        for (_, ring) in &areas {
            self.polygon(ring, style::DRIVABLE, None);
        }
        for e in &map.elements {
            if let ElementKind::Crosswalk { edge2 } = &e.kind {
                let mut ring = xy(&e.points);
                ring.extend(xy(edge2).into_iter().rev());
                let outline = Stroke::solid(style::CROSSWALK.with_alpha(0.45), 1.0);
                self.polygon(&ring, style::CROSSWALK.with_alpha(0.2), Some(outline));
            }
        }
        for e in &map.elements {
            if let ElementKind::LaneCenterline { .. } = e.kind {
                let stroke = Stroke::solid(style::CENTERLINE, style::CENTERLINE_WIDTH);
                self.line(&xy(&e.points), stroke);
            }
        }
        for e in &map.elements {
            if let ElementKind::RoadEdge { .. } = e.kind {
                let stroke = Stroke::solid(style::ROAD_EDGE, style::ROAD_EDGE_WIDTH);
                self.line(&xy(&e.points), stroke);
            }
        }
        for e in &map.elements {
            if let ElementKind::LaneBoundary { mark_type } = e.kind {
                let s = style::mark_style(mark_type);
                let points = xy(&e.points);
                match s.lines {
                    MarkLines::Single(paint) => {
                        let stroke = self.mark_stroke(s.color, paint, style::MARK_WIDTH);
                        self.line(&points, stroke);
                    }
                    MarkLines::Double(left, right) => {
                        let d =
                            style::DOUBLE_OFFSET_M.max(style::DOUBLE_GAP_PX / self.view.px_per_m);
                        let w = style::DOUBLE_MARK_WIDTH;
                        let stroke = self.mark_stroke(s.color, left, w);
                        self.line(&offset(&points, d), stroke);
                        let stroke = self.mark_stroke(s.color, right, w);
                        self.line(&offset(&points, -d), stroke);
                    }
                }
            }
        }
    }

    fn mark_stroke(&self, color: Color, paint: Paint, width: f32) -> Stroke {
        match paint {
            Paint::Solid => Stroke::solid(color, width),
            Paint::Dashed => Stroke::dashed(color, width, self.dash(style::DASH_M)),
            Paint::Dotted => Stroke::dashed(color, 1.0, [1.5, 4.0]),
        }
    }

    fn histories(&mut self, scene: &Scene) {
        for a in &scene.agents {
            let alpha = if a.current().is_some() { 0.75 } else { 0.35 };
            let stroke = Stroke::solid(
                style::agent_color(a.agent_type).with_alpha(alpha),
                style::HISTORY_WIDTH,
            );
            // Runs of consecutive observed steps.
            let mut run: Vec<[f64; 2]> = Vec::new();
            for s in &a.history {
                if s.observed {
                    run.push([s.x, s.y]);
                } else if !run.is_empty() {
                    self.line(&std::mem::take(&mut run), stroke);
                }
            }
            self.line(&run, stroke);
        }
    }

    /// The future of the focal and scored agents and of every agent with a forecast; whether any was
    /// drawn.
    fn truths(&mut self, scene: &Scene, forecasts: &SceneForecasts) -> bool {
        let mut any = false;
        for a in &scene.agents {
            let wanted = matches!(a.category, AgentCategory::Focal | AgentCategory::Scored)
                || forecasts.contains_key(&a.id);
            let Some(future) = a.future.as_ref().filter(|_| wanted) else {
                continue;
            };
            let mut points: Vec<[f64; 2]> = a.current().map(|s| [s.x, s.y]).into_iter().collect();
            points.extend(future.iter().filter(|s| s.observed).map(|s| [s.x, s.y]));
            if points.len() < 2 {
                continue;
            }
            any = true;
            let stroke = Stroke::dashed(style::GROUND_TRUTH, style::TRUTH_WIDTH, [6.0, 4.0]);
            self.line(&points, stroke);
            if let Some(end) = points.last() {
                self.disc(*end, 3.0, style::GROUND_TRUTH, None);
            }
        }
        any
    }

    fn forecasts(&mut self, scene: &Scene, forecasts: &SceneForecasts) {
        let agents: HashMap<&str, &Agent> =
            scene.agents.iter().map(|a| (a.id.as_str(), a)).collect();
        // Sorted for a deterministic picture; the focal agent's last, on top.
        let mut ids: Vec<&String> = forecasts.keys().collect();
        ids.sort_by_key(|id| {
            let focal = agents
                .get(id.as_str())
                .is_some_and(|a| a.category == AgentCategory::Focal);
            (focal, id.as_str())
        });
        for id in ids {
            let (Some(f), Some(a)) = (forecasts.get(id), agents.get(id.as_str())) else {
                continue;
            };
            let color = if a.category == AgentCategory::Focal {
                style::FOCAL_FORECAST
            } else {
                style::FORECAST
            };
            self.modes(a, f, color);
        }
    }

    /// One agent's modes, least likely first, the most likely (the first of equal ones) last, wider
    /// and opaque.
    fn modes(&mut self, agent: &Agent, f: &Forecast, color: Color) {
        let p_max = f.probabilities().fold(0.0, f64::max);
        let best = f.probabilities().position(|p| p == p_max).unwrap_or(0);
        let mut order: Vec<usize> = (0..f.modes.len()).filter(|&m| m != best).collect();
        order.sort_by(|&a, &b| f.modes[a].probability.total_cmp(&f.modes[b].probability));
        order.push(best);
        let start = agent.current().map(|s| [s.x, s.y]);
        for m in order {
            let (width, radius, alpha) = if m == best {
                (style::BEST_MODE_WIDTH, style::BEST_MODE_END_RADIUS, 1.0)
            } else {
                let a = style::mode_opacity(f.modes[m].probability, p_max);
                (style::MODE_WIDTH, style::MODE_END_RADIUS, a)
            };
            let mut points: Vec<[f64; 2]> = start.into_iter().collect();
            points.extend_from_slice(&f.modes[m].positions);
            self.line(&points, Stroke::solid(color.with_alpha(alpha), width));
            if let Some(end) = points.last() {
                self.disc(*end, radius, color.with_alpha(alpha), None);
            }
        }
    }

    fn agents(&mut self, scene: &Scene) {
        for a in &scene.agents {
            let Some(s) = a.current() else {
                continue;
            };
            let fill = style::agent_color(a.agent_type);
            let outline = if a.category == AgentCategory::Focal {
                Stroke::solid(style::FOCAL_FORECAST, 2.0)
            } else if a.id == "AV" {
                Stroke::solid(style::INK, 1.5)
            } else {
                Stroke::solid(style::BACKGROUND, 1.0)
            };
            let ppm = self.view.px_per_m;
            match style::agent_footprint(a.agent_type) {
                None => {
                    let r = (0.5 * ppm).max(3.0) as f32;
                    self.disc([s.x, s.y], r, fill, Some(outline));
                }
                Some([l, w]) => {
                    // Never smaller than 6 px long, so that whole-scene views still show agents.
                    let k = (6.0 / (l * ppm)).max(1.0);
                    let (hl, hw) = (l * k / 2.0, w * k / 2.0);
                    let nose = hl - hw * 0.6;
                    // Rear corners, front shoulders and a nose pointing along the heading.
                    let local = [[-hl, hw], [-hl, -hw], [nose, -hw], [hl, 0.0], [nose, hw]];
                    let (sin, cos) = s.heading.sin_cos();
                    let corners: Vec<[f64; 2]> = local
                        .iter()
                        .map(|[u, v]| [s.x + u * cos - v * sin, s.y + u * sin + v * cos])
                        .collect();
                    self.polygon(&corners, fill, Some(outline));
                }
            }
        }
    }

    fn scale_bar(&mut self) {
        let width_m = self.view.width as f64 / self.view.px_per_m;
        let raw = width_m / 6.0;
        let e = 10f64.powf(raw.log10().floor());
        let length_m = [5.0, 2.0, 1.0]
            .into_iter()
            .map(|m| m * e)
            .find(|&l| l <= raw)
            .unwrap_or(e);
        let length_px = (length_m * self.view.px_per_m) as f32;
        let label = if length_m >= 1.0 {
            format!("{length_m:.0} m")
        } else {
            format!("{length_m} m")
        };
        let x = 16.0;
        let y = self.view.height as f32 - 16.0;
        let plate_w = length_px.max(text::width(&label, 13.0)) + 16.0;
        self.rect(
            [x - 8.0, y - 28.0],
            [x - 8.0 + plate_w, y + 8.0],
            style::PLATE,
        );
        self.rect([x, y - 4.0], [x + length_px, y], style::INK);
        self.rect([x, y - 9.0], [x + 1.5, y], style::INK);
        self.rect(
            [x + length_px - 1.5, y - 9.0],
            [x + length_px, y],
            style::INK,
        );
        self.text([x, y - 13.0], &label, 13.0, style::INK);
    }

    fn title(&mut self, scene: &Scene, forecasts: &SceneForecasts, notes: &[String]) {
        let mut facts = Vec::new();
        if !scene.city.is_empty() {
            facts.push(scene.city.clone());
        }
        facts.push(format!("{} agents", scene.agents.len()));
        if let Some(k) = forecasts.values().map(|f| f.modes.len()).max() {
            facts.push(format!("{} forecasts, K = {k}", forecasts.len()));
        }
        let mut lines = vec![
            (scene.scenario_id.clone(), 15.0f32),
            (facts.join(" · "), 13.0),
        ];
        lines.extend(notes.iter().map(|n| (n.clone(), 13.0)));
        let w = lines
            .iter()
            .map(|(t, s)| text::width(t, *s))
            .fold(0.0, f32::max);
        let h: f32 = lines.iter().map(|(_, s)| s + 5.0).sum();
        self.rect([8.0, 8.0], [24.0 + w, 16.0 + h], style::PLATE);
        let mut y = 12.0;
        for (t, s) in lines {
            y += s + 5.0;
            self.text([16.0, y - 4.0], &t, s, style::INK);
        }
    }

    fn legend(&mut self, scene: &Scene, forecasts: &SceneForecasts, truths: bool) {
        let focal = scene.focal().map(|a| a.id.as_str());
        let mut rows: Vec<(&str, Stroke)> = Vec::new();
        if focal.is_some_and(|id| forecasts.contains_key(id)) {
            rows.push((
                "focal forecast",
                Stroke::solid(style::FOCAL_FORECAST, style::BEST_MODE_WIDTH),
            ));
        }
        if forecasts.keys().any(|id| Some(id.as_str()) != focal) {
            rows.push((
                "forecasts",
                Stroke::solid(style::FORECAST, style::BEST_MODE_WIDTH),
            ));
        }
        if truths {
            rows.push((
                "ground truth",
                Stroke::dashed(style::GROUND_TRUTH, style::TRUTH_WIDTH, [6.0, 4.0]),
            ));
        }
        rows.push((
            "history",
            Stroke::solid(
                style::agent_color(AgentType::Vehicle).with_alpha(0.75),
                style::HISTORY_WIDTH,
            ),
        ));
        let size = 12.0;
        let text_w = rows
            .iter()
            .map(|(t, _)| text::width(t, size))
            .fold(0.0, f32::max);
        let w = 16.0 + 24.0 + 8.0 + text_w;
        let h = 8.0 + 18.0 * rows.len() as f32;
        let x0 = self.view.width as f32 - 8.0 - w;
        let y0 = self.view.height as f32 - 8.0 - h;
        self.rect([x0, y0], [x0 + w, y0 + h], style::PLATE);
        for (i, (label, stroke)) in rows.into_iter().enumerate() {
            let y = y0 + 4.0 + 18.0 * i as f32 + 9.0;
            self.shapes.push(Shape::Line {
                points: vec![[x0 + 8.0, y], [x0 + 32.0, y]],
                stroke,
            });
            self.text([x0 + 40.0, y + 4.0], label, size, style::INK);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offsets_go_left_of_the_direction_of_travel() {
        // Eastwards: left is north.
        let o = offset(&[[0.0, 0.0], [10.0, 0.0]], 1.0);
        assert_eq!(o, vec![[0.0, 1.0], [10.0, 1.0]]);
        let o = offset(&[[0.0, 0.0], [0.0, 10.0]], -2.0);
        // Northwards, offset right: east.
        assert_eq!(o, vec![[2.0, 0.0], [2.0, 10.0]]);
    }
}

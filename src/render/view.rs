//! The world → pixel transform of a picture: a window of the global frame, east to the right and north
//! up (pixel rows grow downwards, so y flips).

/// Which part of the scene a picture shows.
#[derive(Clone, Debug, PartialEq)]
pub enum Window {
    /// A square of `size_m` metres centred on an agent's current position: the named agent, else the
    /// focal agent (else the first agent with a forecast, else the whole scene).
    Around { agent: Option<String>, size_m: f64 },
    /// Everything: the map, every agent's track and every forecast.
    Whole,
}

impl Default for Window {
    fn default() -> Self {
        Window::Around {
            agent: None,
            size_m: 120.0,
        }
    }
}

/// Maps world metres to pixels: `center` lands in the middle of a `width × height` picture at
/// `px_per_m` pixels per metre.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct View {
    pub center: [f64; 2],
    pub px_per_m: f64,
    pub width: u32,
    pub height: u32,
}

impl View {
    /// A `width`-pixel-wide view of the bounding box `[min, max]`; the height follows the box's aspect
    /// (between a quarter and twice the width, the box fitting inside).
    pub fn fit(min: [f64; 2], max: [f64; 2], width: u32) -> View {
        let w = (max[0] - min[0]).max(1.0);
        let h = (max[1] - min[1]).max(1.0);
        let width_px = width.max(1) as f64;
        let height_px = (width_px * h / w).clamp(width_px / 4.0, 2.0 * width_px);
        View {
            center: [(min[0] + max[0]) / 2.0, (min[1] + max[1]) / 2.0],
            px_per_m: (width_px / w).min(height_px / h),
            width: width.max(1),
            height: height_px.round().max(1.0) as u32,
        }
    }

    /// A square view of `size_m` metres around `center`.
    pub fn square(center: [f64; 2], size_m: f64, width: u32) -> View {
        let width = width.max(1);
        View {
            center,
            px_per_m: width as f64 / size_m.max(1e-3),
            width,
            height: width,
        }
    }

    /// The pixel position of world point `(x, y)` (continuous: pixel `(i, j)` covers `[i, i+1) × [j, j+1)`).
    pub fn to_pixel(&self, x: f64, y: f64) -> [f32; 2] {
        [
            (self.width as f64 / 2.0 + (x - self.center[0]) * self.px_per_m) as f32,
            (self.height as f64 / 2.0 - (y - self.center[1]) * self.px_per_m) as f32,
        ]
    }

    /// The world extent of the picture, `[min, max]`.
    pub fn world_bounds(&self) -> ([f64; 2], [f64; 2]) {
        let hw = self.width as f64 / 2.0 / self.px_per_m;
        let hh = self.height as f64 / 2.0 / self.px_per_m;
        (
            [self.center[0] - hw, self.center[1] - hh],
            [self.center[0] + hw, self.center[1] + hh],
        )
    }

    /// Whether the pixel-space box `[min, max]` overlaps the picture widened by `margin` pixels.
    pub fn overlaps(&self, min: [f32; 2], max: [f32; 2], margin: f32) -> bool {
        max[0] >= -margin
            && max[1] >= -margin
            && min[0] <= self.width as f32 + margin
            && min[1] <= self.height as f32 + margin
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn north_is_up_and_the_center_is_in_the_middle() {
        let v = View::square([100.0, 50.0], 100.0, 1000);
        assert_eq!(v.to_pixel(100.0, 50.0), [500.0, 500.0]);
        // 10 m east → 100 px right; 10 m north → 100 px up.
        assert_eq!(v.to_pixel(110.0, 60.0), [600.0, 400.0]);
        let (min, max) = v.world_bounds();
        assert_eq!(v.to_pixel(min[0], max[1]), [0.0, 0.0]);
    }

    #[test]
    fn a_fitted_box_stays_inside() {
        let v = View::fit([0.0, 0.0], [400.0, 100.0], 800);
        assert_eq!(v.height, 200);
        let [x0, y0] = v.to_pixel(0.0, 0.0);
        let [x1, y1] = v.to_pixel(400.0, 100.0);
        assert!(x0 >= -1e-3 && x1 <= 800.001 && y1 >= -1e-3 && y0 <= 200.001);
        // A very tall box: height is capped at twice the width and the box shrinks to fit.
        let v = View::fit([0.0, 0.0], [10.0, 1000.0], 100);
        assert_eq!(v.height, 200);
        assert!((v.px_per_m - 0.2).abs() < 1e-9);
    }
}

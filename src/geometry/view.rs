//! Affine maps of pixel coordinates, for synthesised views (ASIFT, MODS): a view of a photo is
//! the photo under `x' = M x + t`, pixel-centre convention (origin at the centre of the
//! top-left pixel). A model fitted to matches in a view's coordinates is carried back exactly.

use nalgebra::Matrix3;

use super::{GeometryModel, Point};

/// `[a, b, tx, c, d, ty]`: `x' = a x + b y + tx`, `y' = c x + d y + ty`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Affine(pub [f64; 6]);

impl Affine {
    pub const IDENTITY: Affine = Affine([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);

    /// Counter-clockwise on screen (y down) by `degrees` about the origin.
    pub fn rotation(degrees: f64) -> Self {
        // Quarter turns exactly, so that they move pixels without resampling them.
        let quarter = degrees / 90.0;
        let (s, c) = if quarter == quarter.round() {
            [(0.0, 1.0), (1.0, 0.0), (0.0, -1.0), (-1.0, 0.0)][quarter.rem_euclid(4.0) as usize]
        } else {
            degrees.to_radians().sin_cos()
        };
        Affine([c, s, 0.0, -s, c, 0.0])
    }

    pub fn scale(sx: f64, sy: f64) -> Self {
        Affine([sx, 0.0, 0.0, 0.0, sy, 0.0])
    }

    pub fn translation(tx: f64, ty: f64) -> Self {
        Affine([1.0, 0.0, tx, 0.0, 1.0, ty])
    }

    /// A resampling of a `from`-pixel-wide axis to `to` pixels along x and y, as image
    /// resizers do: pixel edges line up, so centres map by `(x + 0.5) r - 0.5`.
    pub fn resize(from: [u32; 2], to: [u32; 2]) -> Self {
        let (rx, ry) = (to[0] as f64 / from[0] as f64, to[1] as f64 / from[1] as f64);
        Affine([rx, 0.0, 0.5 * rx - 0.5, 0.0, ry, 0.5 * ry - 0.5])
    }

    /// `self` first, then `next`.
    pub fn then(&self, next: &Affine) -> Affine {
        let [a, b, tx, c, d, ty] = self.0;
        let [e, f, ux, g, h, uy] = next.0;
        Affine([e * a + f * c, e * b + f * d, e * tx + f * ty + ux, g * a + h * c, g * b + h * d, g * tx + h * ty + uy])
    }

    pub fn inverse(&self) -> Option<Affine> {
        let [a, b, tx, c, d, ty] = self.0;
        let det = a * d - b * c;
        if det.abs() < 1e-12 || !det.is_finite() {
            return None;
        }
        let (ia, ib, ic, id) = (d / det, -b / det, -c / det, a / det);
        Some(Affine([ia, ib, -(ia * tx + ib * ty), ic, id, -(ic * tx + id * ty)]))
    }

    pub fn apply(&self, p: Point) -> Point {
        let [a, b, tx, c, d, ty] = self.0;
        [a * p[0] + b * p[1] + tx, c * p[0] + d * p[1] + ty]
    }

    pub fn matrix(&self) -> Matrix3<f64> {
        let [a, b, tx, c, d, ty] = self.0;
        Matrix3::new(a, b, tx, c, d, ty, 0.0, 0.0, 1.0)
    }
}

/// A model fitted from photo A to a view `B' = T B` of photo B, as a model from A to B:
/// a homography `T⁻¹ H'`, a fundamental matrix `Tᵀ F'` (from `x_B'ᵀ F' x_A = 0`).
pub fn model_in_original(kind: GeometryModel, model: &Matrix3<f64>, to_view: &Affine) -> Option<Matrix3<f64>> {
    let t = to_view.matrix();
    match kind {
        GeometryModel::Homography => Some(to_view.inverse()?.matrix() * model),
        GeometryModel::Fundamental => Some(t.transpose() * model),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{project, sampson_distance};

    fn close(p: Point, q: Point) -> bool {
        (p[0] - q[0]).abs() < 1e-9 && (p[1] - q[1]).abs() < 1e-9
    }

    #[test]
    fn maps_and_their_inverses_round_trip() {
        let maps = [
            Affine::rotation(90.0),
            Affine::rotation(33.0).then(&Affine::scale(0.25, 1.0)).then(&Affine::translation(12.0, -3.5)),
            Affine::resize([640, 480], [320, 240]),
        ];
        for m in maps {
            let inv = m.inverse().unwrap();
            for p in [[0.0, 0.0], [639.0, 479.0], [17.25, 300.5]] {
                assert!(close(inv.apply(m.apply(p)), p), "{m:?} {p:?}");
            }
        }
        // A quarter turn on screen: right becomes up.
        assert!(close(Affine::rotation(90.0).apply([1.0, 0.0]), [0.0, -1.0]));
        // Halving: the first and last pixels' outer edges stay put.
        assert!(close(Affine::resize([4, 4], [2, 2]).apply([0.5, 0.5]), [0.0, 0.0]));
        assert!(Affine::scale(0.0, 1.0).inverse().is_none());
    }

    #[test]
    fn models_are_carried_back_exactly() {
        let h = Matrix3::new(0.9, 0.1, 5.0, -0.05, 1.1, -3.0, 1e-4, 2e-4, 1.0);
        let t = Affine::rotation(-90.0).then(&Affine::translation(479.0, 0.0)).then(&Affine::scale(0.5, 1.0));
        // Matches A -> B' where B' = T B and B = H A.
        let pts = [[10.0, 20.0], [300.0, 40.0], [150.0, 400.0], [600.0, 300.0]];
        let h_view = t.matrix() * h;
        let back = model_in_original(GeometryModel::Homography, &h_view, &t).unwrap();
        for p in pts {
            assert!(close(project(&back, p), project(&h, p)));
        }
        // A fundamental matrix of B' carried back holds for the B points.
        let f = Matrix3::new(0.0, -1e-3, 0.2, 1e-3, 0.0, -0.5, -0.1, 0.4, 1e-2);
        let f_view = t.inverse().unwrap().matrix().transpose() * f;
        let f_back = model_in_original(GeometryModel::Fundamental, &f_view, &t).unwrap();
        for p in pts {
            let q = project(&h, p);
            assert!((sampson_distance(&f_back, p, q) - sampson_distance(&f, p, q)).abs() < 1e-9);
        }
    }
}

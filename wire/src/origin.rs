//! A session's origin: the one place where world coordinates (f64, as large as a georeferenced
//! network's, 2e5–6e6 m in UTM) become the local f32 coordinates that cross the wire, and back.
//!
//! f32 resolves 1 mm only up to about 16 km from zero, so a client picks an origin near its
//! network (the centre of its bounding box), sends it once in f64 at open
//! ([`crate::SessionConfig::origin_x`]) and every position relative to it.

/// World coordinates (m) of a session's local (0, 0).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Origin {
    /// World x, m.
    pub x: f64,
    /// World y, m.
    pub y: f64,
}

impl Origin {
    /// The origin of a network whose bounding box is `(min, max)`: its centre, rounded to whole
    /// metres (so the same network moved by whole metres gets an origin moved by exactly as much,
    /// and identical local coordinates).
    pub fn centre_of(min: (f64, f64), max: (f64, f64)) -> Self {
        Self {
            x: (0.5 * (min.0 + max.0)).round(),
            y: (0.5 * (min.1 + max.1)).round(),
        }
    }

    /// Local coordinates of the world point `(x, y)`, in f64 (the difference is taken before any
    /// rounding to f32).
    pub fn local(&self, x: f64, y: f64) -> (f64, f64) {
        (x - self.x, y - self.y)
    }

    /// Local coordinates of the world point `(x, y)` as they travel on the wire.
    pub fn local_f32(&self, x: f64, y: f64) -> (f32, f32) {
        let (lx, ly) = self.local(x, y);
        (lx as f32, ly as f32)
    }

    /// World coordinates of the local point `(x, y)`.
    pub fn world(&self, x: f64, y: f64) -> (f64, f64) {
        (x + self.x, y + self.y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn local_f32_is_exact_to_a_millimetre_where_world_f32_is_not() {
        let o = Origin::centre_of((449_000.0, 5_599_000.0), (451_000.0, 5_601_000.0));
        assert_eq!((o.x, o.y), (450_000.0, 5_600_000.0));
        let (wx, wy) = (450_123.456_7, 5_600_765.432_1);
        let (lx, ly) = o.local_f32(wx, wy);
        let (bx, by) = o.world(lx as f64, ly as f64);
        assert!((bx - wx).abs() < 1e-4 && (by - wy).abs() < 1e-4);
        // The same point as world f32 is off by centimetres.
        assert!((wy as f32 as f64 - wy).abs() > 0.01);
    }

    #[test]
    fn a_network_moved_by_whole_metres_has_the_same_local_coordinates() {
        let (dx, dy) = (450_000.0, 5_600_000.0);
        let a = Origin::centre_of((-12.3, 4.56), (987.65, 1234.5));
        let b = Origin::centre_of((-12.3 + dx, 4.56 + dy), (987.65 + dx, 1234.5 + dy));
        assert_eq!((b.x - a.x, b.y - a.y), (dx, dy));
        for (x, y) in [(3.21, 7.89), (500.01, 1000.99), (-12.3, 4.56)] {
            assert_eq!(a.local_f32(x, y), b.local_f32(x + dx, y + dy));
        }
    }
}

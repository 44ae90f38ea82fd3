//! Class maps <-> polygons: 8-connected components, outer boundary tracing on the pixel-corner
//! grid, Douglas-Peucker simplification, and even-odd scanline filling at pixel centres.
//!
//! Coordinates are `(x, y)` in pixels with the origin at the top-left corner of the top-left
//! pixel (Ultralytics and Foxglove ImageAnnotations use the same convention): pixel `(row, col)`
//! covers `[col, col + 1] x [row, row + 1]`. A traced boundary therefore encloses exactly the
//! pixels of its component, and filling it at pixel centres gives them back.

/// A closed polygon, `(x, y)` vertices in pixel-corner coordinates, the last joined to the first.
pub type Polygon = Vec<(f64, f64)>;

/// Polygon extraction settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolygonOptions {
    /// Douglas-Peucker tolerance in pixels.
    pub tolerance_px: f64,
    /// Components with fewer pixels are dropped.
    pub min_area_px: usize,
}

impl Default for PolygonOptions {
    fn default() -> Self {
        Self {
            tolerance_px: 0.75,
            min_area_px: 8,
        }
    }
}

/// A connected component: its id in the label image (1-based), code, pixel count and first
/// pixel in raster order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Component {
    pub id: u32,
    pub code: u8,
    pub area: usize,
    pub first: (usize, usize),
}

/// 8-connected components of the non-zero codes of `map` (`w x h`, row-major); a component has
/// one code. Returns the component id per pixel (0 for background) and the components.
pub fn components(map: &[u8], w: usize, h: usize) -> (Vec<u32>, Vec<Component>) {
    assert_eq!(map.len(), w * h, "class map size");
    let mut ids = vec![0u32; w * h];
    let mut comps = Vec::new();
    let mut stack = Vec::new();
    for start in 0..w * h {
        let code = map[start];
        if code == 0 || ids[start] != 0 {
            continue;
        }
        let id = comps.len() as u32 + 1;
        ids[start] = id;
        stack.push(start);
        let mut area = 0;
        while let Some(p) = stack.pop() {
            area += 1;
            let (r, c) = (p / w, p % w);
            for dr in -1i64..=1 {
                for dc in -1i64..=1 {
                    let (rr, cc) = (r as i64 + dr, c as i64 + dc);
                    if rr < 0 || cc < 0 || rr >= h as i64 || cc >= w as i64 {
                        continue;
                    }
                    let q = rr as usize * w + cc as usize;
                    if ids[q] == 0 && map[q] == code {
                        ids[q] = id;
                        stack.push(q);
                    }
                }
            }
        }
        comps.push(Component {
            id,
            code,
            area,
            first: (start / w, start % w),
        });
    }
    (ids, comps)
}

/// Outer boundary of component `c` as the corner vertices of its pixel outline, clockwise on
/// screen (interior on the right), starting at the top-left corner of `c.first`. Diagonal
/// pinches are walked around, so the whole 8-connected component is enclosed; holes are not
/// traced.
pub(crate) fn trace_outer(ids: &[u32], w: usize, h: usize, c: &Component) -> Vec<(i64, i64)> {
    let inside = |row: i64, col: i64| -> bool {
        row >= 0 && col >= 0 && (row as usize) < h && (col as usize) < w && ids[row as usize * w + col as usize] == c.id
    };
    let start = (c.first.1 as i64, c.first.0 as i64);
    let start_dir = (1i64, 0i64);
    let (mut x, mut y) = start;
    let (mut dx, mut dy) = start_dir;
    let mut out = vec![start];
    let max_steps = 4 * (w + 1) * (h + 1);
    for _ in 0..max_steps {
        x += dx;
        y += dy;
        // Pixels ahead of vertex (x, y) to the left and to the right of the direction.
        let al = inside(y + (dy - dx - 1) / 2, x + (dx + dy - 1) / 2);
        let ar = inside(y + (dy + dx - 1) / 2, x + (dx - dy - 1) / 2);
        let (ndx, ndy) = if al {
            (dy, -dx)
        } else if ar {
            (dx, dy)
        } else {
            (-dy, dx)
        };
        if (x, y) == start && (ndx, ndy) == start_dir {
            break;
        }
        if (ndx, ndy) != (dx, dy) {
            out.push((x, y));
        }
        (dx, dy) = (ndx, ndy);
    }
    out
}

fn seg_dist(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    let (vx, vy) = (b.0 - a.0, b.1 - a.1);
    let (wx, wy) = (p.0 - a.0, p.1 - a.1);
    let l2 = vx * vx + vy * vy;
    if l2 == 0.0 {
        return (wx * wx + wy * wy).sqrt();
    }
    let t = ((wx * vx + wy * vy) / l2).clamp(0.0, 1.0);
    let (dx, dy) = (wx - t * vx, wy - t * vy);
    (dx * dx + dy * dy).sqrt()
}

/// Douglas-Peucker on the open chain `pts[i0..=i1]`, marking kept vertices.
fn dp_chain(pts: &[(f64, f64)], i0: usize, i1: usize, eps: f64, keep: &mut [bool]) {
    let mut stack = vec![(i0, i1)];
    while let Some((a, b)) = stack.pop() {
        if b <= a + 1 {
            continue;
        }
        let (mut best, mut best_d) = (a, -1.0);
        for (i, &p) in pts.iter().enumerate().take(b).skip(a + 1) {
            let d = seg_dist(p, pts[a], pts[b % pts.len()]);
            if d > best_d {
                best = i;
                best_d = d;
            }
        }
        if best_d > eps {
            keep[best] = true;
            stack.push((a, best));
            stack.push((best, b));
        }
    }
}

/// Douglas-Peucker simplification of a closed polygon with tolerance `eps` (pixels): split at
/// the first vertex and the vertex farthest from it, simplify both chains. Outlines that would
/// collapse below 3 vertices are returned unchanged.
pub(crate) fn simplify_closed(poly: &[(f64, f64)], eps: f64) -> Polygon {
    let n = poly.len();
    if n <= 3 || eps <= 0.0 {
        return poly.to_vec();
    }
    let d2 = |p: (f64, f64)| (p.0 - poly[0].0).powi(2) + (p.1 - poly[0].1).powi(2);
    let far = (1..n)
        .max_by(|&a, &b| d2(poly[a]).total_cmp(&d2(poly[b])))
        .unwrap_or(n / 2);
    let mut keep = vec![false; n];
    keep[0] = true;
    keep[far] = true;
    dp_chain(poly, 0, far, eps, &mut keep);
    // The second chain closes back on vertex 0 (index n wraps).
    let mut ext: Vec<(f64, f64)> = poly.to_vec();
    ext.push(poly[0]);
    let mut keep_ext = keep.clone();
    keep_ext.push(true);
    dp_chain(&ext, far, n, eps, &mut keep_ext);
    let out: Polygon = poly
        .iter()
        .zip(&keep_ext[..n])
        .filter(|(_, &k)| k)
        .map(|(&p, _)| p)
        .collect();
    // A sliver thinner than `eps` collapses to a segment: keep its exact outline instead.
    if out.len() < 3 {
        poly.to_vec()
    } else {
        out
    }
}

/// Shoelace area of a closed polygon (pixels squared, unsigned).
pub(crate) fn polygon_area(poly: &[(f64, f64)]) -> f64 {
    let n = poly.len();
    let mut s = 0.0;
    for i in 0..n {
        let (a, b) = (poly[i], poly[(i + 1) % n]);
        s += a.0 * b.1 - b.0 * a.1;
    }
    s.abs() / 2.0
}

/// Simplified outer polygons of every class region of a class map (codes `1 + class id`; codes
/// above `num_classes` are ignored), as `(class id, polygon)` in raster order of the
/// components. Components below `min_area_px` and polygons with fewer than 3 vertices are
/// dropped.
pub fn class_polygons(
    map: &[u8],
    w: usize,
    h: usize,
    num_classes: usize,
    opts: &PolygonOptions,
) -> Vec<(usize, Polygon)> {
    let masked: Vec<u8> = map
        .iter()
        .map(|&c| if (c as usize) <= num_classes { c } else { 0 })
        .collect();
    let (ids, comps) = components(&masked, w, h);
    comps
        .iter()
        .filter(|c| c.area >= opts.min_area_px.max(1))
        .filter_map(|c| {
            let corners: Vec<(f64, f64)> = trace_outer(&ids, w, h, c)
                .into_iter()
                .map(|(x, y)| (x as f64, y as f64))
                .collect();
            let poly = simplify_closed(&corners, opts.tolerance_px);
            (poly.len() >= 3 && polygon_area(&poly) > 0.0).then(|| (c.code as usize - 1, poly))
        })
        .collect()
}

/// Even-odd scanline fill: calls `span(row, col0, col1)` for every half-open run of pixels
/// whose centres lie inside `poly`, clipped to the `w x h` image.
pub(crate) fn fill_spans(poly: &[(f64, f64)], w: usize, h: usize, mut span: impl FnMut(usize, usize, usize)) {
    let n = poly.len();
    if n < 3 {
        return;
    }
    let ymin = poly.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let ymax = poly.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
    if !ymin.is_finite() || !ymax.is_finite() {
        return;
    }
    let r0 = (ymin - 0.5).ceil().max(0.0) as usize;
    let r1 = ((ymax - 0.5).floor() + 1.0).clamp(0.0, h as f64) as usize;
    let mut xs = Vec::new();
    for row in r0..r1 {
        let yc = row as f64 + 0.5;
        xs.clear();
        for i in 0..n {
            let (a, b) = (poly[i], poly[(i + 1) % n]);
            if (a.1 <= yc) != (b.1 <= yc) {
                xs.push(a.0 + (yc - a.1) * (b.0 - a.0) / (b.1 - a.1));
            }
        }
        xs.sort_by(f64::total_cmp);
        for pair in xs.chunks_exact(2) {
            // Pixel centres col + 0.5 in [x0, x1).
            let c0 = (pair[0] - 0.5).ceil().clamp(0.0, w as f64) as usize;
            let c1 = (pair[1] - 0.5).ceil().clamp(0.0, w as f64) as usize;
            if c1 > c0 {
                span(row, c0, c1);
            }
        }
    }
}

/// Class map (`1 + class id`, 0 background) of polygons. Outer outlines fill the holes of their
/// regions, so polygons are painted largest first: a region enclosed by another one (a chamber
/// inside a ring-shaped neighbour) stays on top. Equal areas keep their order.
pub fn rasterize(polys: &[(usize, Polygon)], w: usize, h: usize) -> Vec<u8> {
    let mut map = vec![0u8; w * h];
    let mut order: Vec<(f64, &(usize, Polygon))> = polys.iter().map(|p| (polygon_area(&p.1), p)).collect();
    order.sort_by(|a, b| b.0.total_cmp(&a.0));
    for (_, (class, poly)) in order {
        let code = u8::try_from(class + 1).unwrap_or(u8::MAX);
        fill_spans(poly, w, h, |row, c0, c1| map[row * w + c0..row * w + c1].fill(code));
    }
    map
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map_from(rows: &[&str]) -> (Vec<u8>, usize, usize) {
        let h = rows.len();
        let w = rows[0].len();
        let m = rows
            .iter()
            .flat_map(|r| r.bytes().map(|b| if b == b'.' { 0 } else { b - b'0' }))
            .collect();
        (m, w, h)
    }

    #[test]
    fn exact_trace_fills_back_to_the_component() {
        let (m, w, h) = map_from(&[
            "..........",
            ".111...2..",
            ".1.1..222.",
            ".111.2222.",
            "....1..2..",
            "...1......",
            "..11.....3",
        ]);
        let (ids, comps) = components(&m, w, h);
        // 8-connectivity joins the 1-ring and the diagonal tail; 2 and 3 are separate.
        assert_eq!(comps.len(), 3, "{comps:?}");
        for c in &comps {
            let poly: Polygon = trace_outer(&ids, w, h, c)
                .into_iter()
                .map(|(x, y)| (x as f64, y as f64))
                .collect();
            let filled = rasterize(&[(c.code as usize - 1, poly)], w, h);
            for p in 0..w * h {
                let in_comp = ids[p] == c.id;
                // The ring's hole (one pixel) is filled: outer contours only.
                let is_hole = c.code == 1 && p == 2 * w + 2;
                assert_eq!(filled[p] != 0, in_comp || is_hole, "pixel {p} of component {c:?}");
            }
        }
    }

    #[test]
    fn single_pixel_and_simplified_disc() {
        let (m, w, h) = map_from(&["...", ".5.", "..."]);
        let polys = class_polygons(
            &m,
            w,
            h,
            7,
            &PolygonOptions {
                tolerance_px: 0.75,
                min_area_px: 1,
            },
        );
        assert_eq!(polys.len(), 1);
        assert_eq!(polys[0].0, 4);
        assert!(polys[0].1.len() >= 3);

        let (w, h) = (64, 64);
        let m: Vec<u8> = (0..w * h)
            .map(|p| {
                let (r, c) = ((p / w) as f64 + 0.5, (p % w) as f64 + 0.5);
                u8::from((r - 30.0).powi(2) + (c - 33.0).powi(2) < 15.0f64.powi(2))
            })
            .collect();
        let polys = class_polygons(&m, w, h, 7, &PolygonOptions::default());
        assert_eq!(polys.len(), 1);
        assert!(polys[0].1.len() < 60, "simplified to {} vertices", polys[0].1.len());
        let back = rasterize(&polys, w, h);
        let inter = m.iter().zip(&back).filter(|(a, b)| **a == 1 && **b == 1).count();
        let union = m.iter().zip(&back).filter(|(a, b)| **a == 1 || **b == 1).count();
        assert!(inter as f64 / union as f64 > 0.95);
    }
}

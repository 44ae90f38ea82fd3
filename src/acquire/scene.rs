//! The `/scene` of an acquisition run (`foxglove.SceneUpdate`, metres): the heart as a coarse
//! blocky surface of the label volume (the exposed faces of a coarse voxel grid, one translucent
//! triangle list per segmentation class), the reference A4C plane, the probe, and the live B-mode
//! image in its plane ([`ImageMesh`]: a polar grid over the sector with per-vertex grey levels),
//! the last two locked to the `probe` frame so that `/tf` moves them.

use crate::anatomy::NUM_CLASSES;
use crate::logs::{class_color, timestamp, topics::frame, MM_PER_M};
use crate::sim::{ProbePose, SectorGeometry};
use crate::volume::LabelVolume;
use foxglove::messages::{
    scene_entity_deletion, Color, CubePrimitive, Point3, Pose, Quaternion, SceneEntity, SceneEntityDeletion,
    SceneUpdate, TriangleListPrimitive, Vector3,
};
use std::collections::HashMap;

/// Segments of the sector fan.
const FAN_SEGMENTS: usize = 24;

fn identity_pose() -> Pose {
    Pose {
        position: Some(Vector3 { x: 0.0, y: 0.0, z: 0.0 }),
        orientation: Some(Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }),
    }
}

fn pose_m(p: &ProbePose) -> Pose {
    let t = p.world_from_probe.translation.vector / MM_PER_M;
    let q = p.world_from_probe.rotation;
    Pose {
        position: Some(Vector3 { x: t.x, y: t.y, z: t.z }),
        orientation: Some(Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        }),
    }
}

fn entity(id: &str, frame_id: &str, log_time_ns: u64) -> SceneEntity {
    SceneEntity {
        timestamp: Some(timestamp(log_time_ns)),
        frame_id: frame_id.to_string(),
        id: id.to_string(),
        lifetime: None,
        frame_locked: true,
        metadata: Vec::new(),
        arrows: Vec::new(),
        cubes: Vec::new(),
        spheres: Vec::new(),
        cylinders: Vec::new(),
        lines: Vec::new(),
        triangles: Vec::new(),
        texts: Vec::new(),
        models: Vec::new(),
    }
}

/// Triangle fan of the imaging sector in the probe frame (x-z plane, metres).
fn sector_fan(geom: &SectorGeometry, color: Color) -> TriangleListPrimitive {
    let d = geom.depth_mm / MM_PER_M;
    let h = geom.half_angle_rad();
    let arc: Vec<Point3> = (0..=FAN_SEGMENTS)
        .map(|i| {
            let a = -h + 2.0 * h * i as f64 / FAN_SEGMENTS as f64;
            Point3 {
                x: d * a.sin(),
                y: 0.0,
                z: d * a.cos(),
            }
        })
        .collect();
    let mut points = Vec::with_capacity(3 * FAN_SEGMENTS);
    for w in arc.windows(2) {
        points.extend([Point3 { x: 0.0, y: 0.0, z: 0.0 }, w[0], w[1]]);
    }
    TriangleListPrimitive {
        pose: Some(identity_pose()),
        points,
        color: Some(color),
        colors: Vec::new(),
        indices: Vec::new(),
    }
}

/// Entity id of the probe body.
pub(crate) const PROBE_ID: &str = "probe";
/// Entity id of the B-mode image in its plane.
pub const IMAGE_ID: &str = "us-image";

/// The probe body, in the `probe` frame (the image sector is [`ImageMesh`]'s entity).
pub(crate) fn probe_entity(log_time_ns: u64) -> SceneEntity {
    let mut e = entity(PROBE_ID, frame::PROBE, log_time_ns);
    e.cubes.push(CubePrimitive {
        pose: Some(Pose {
            position: Some(Vector3 {
                x: 0.0,
                y: 0.0,
                z: -0.02,
            }),
            orientation: Some(Quaternion {
                x: 0.0,
                y: 0.0,
                z: 0.0,
                w: 1.0,
            }),
        }),
        size: Some(Vector3 {
            x: 0.025,
            y: 0.012,
            z: 0.04,
        }),
        color: Some(Color {
            r: 0.55,
            g: 0.55,
            b: 0.6,
            a: 1.0,
        }),
    });
    e
}

/// The reference A4C image plane, in the world frame.
pub(crate) fn reference_plane_entity(geom: &SectorGeometry, reference: &ProbePose, log_time_ns: u64) -> SceneEntity {
    let mut e = entity("reference-a4c", frame::WORLD, log_time_ns);
    let mut fan = sector_fan(
        geom,
        Color {
            r: 0.2,
            g: 0.9,
            b: 0.3,
            a: 0.15,
        },
    );
    fan.pose = Some(pose_m(reference));
    e.triangles.push(fan);
    e
}

/// The heart: for each segmentation class, the faces between a coarse cell of that class and a
/// neighbour of another label (cells of about `cell_mm`, labelled by their centre voxel).
pub(crate) fn heart_entity(vol: &LabelVolume, cell_mm: f64, log_time_ns: u64) -> SceneEntity {
    let sp = vol.spacing_mm();
    let min_sp = sp.iter().copied().fold(f64::INFINITY, f64::min).max(1e-6);
    let s = ((cell_mm / min_sp).round() as usize).max(1);
    let n = vol.dims.map(|d| d.div_ceil(s));
    let label = |c: [usize; 3]| -> u8 {
        let v = c.map(|x| x * s + s / 2);
        let (i, j, k) = (
            v[0].min(vol.dims[0] - 1),
            v[1].min(vol.dims[1] - 1),
            v[2].min(vol.dims[2] - 1),
        );
        let code = vol.get(i, j, k);
        if (1..=NUM_CLASSES as u8).contains(&code) {
            code
        } else {
            0
        }
    };
    let mut cells = vec![0u8; n[0] * n[1] * n[2]];
    for k in 0..n[2] {
        for j in 0..n[1] {
            for i in 0..n[0] {
                cells[i + n[0] * (j + n[1] * k)] = label([i, j, k]);
            }
        }
    }
    let at = |i: i64, j: i64, k: i64| -> u8 {
        if i < 0 || j < 0 || k < 0 || i >= n[0] as i64 || j >= n[1] as i64 || k >= n[2] as i64 {
            0
        } else {
            cells[i as usize + n[0] * (j as usize + n[1] * k as usize)]
        }
    };
    // Corner (ci, cj, ck) of the coarse grid sits at voxel coordinate c * s - 0.5.
    let corner_world = |c: [i64; 3]| -> Point3 {
        let v = nalgebra::Point3::new(
            c[0] as f64 * s as f64 - 0.5,
            c[1] as f64 * s as f64 - 0.5,
            c[2] as f64 * s as f64 - 0.5,
        );
        let w = vol.voxel_to_world(&v);
        Point3 {
            x: w.x / MM_PER_M,
            y: w.y / MM_PER_M,
            z: w.z / MM_PER_M,
        }
    };
    // The 6 faces: neighbour offset and the 4 corner offsets of the shared face.
    const FACES: [([i64; 3], [[i64; 3]; 4]); 6] = [
        ([-1, 0, 0], [[0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1]]),
        ([1, 0, 0], [[1, 0, 0], [1, 0, 1], [1, 1, 1], [1, 1, 0]]),
        ([0, -1, 0], [[0, 0, 0], [0, 0, 1], [1, 0, 1], [1, 0, 0]]),
        ([0, 1, 0], [[0, 1, 0], [1, 1, 0], [1, 1, 1], [0, 1, 1]]),
        ([0, 0, -1], [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]),
        ([0, 0, 1], [[0, 0, 1], [0, 1, 1], [1, 1, 1], [1, 0, 1]]),
    ];
    struct Mesh {
        points: Vec<Point3>,
        index_of: HashMap<[i64; 3], u32>,
        indices: Vec<u32>,
    }
    let mut meshes: Vec<Mesh> = (0..NUM_CLASSES)
        .map(|_| Mesh {
            points: Vec::new(),
            index_of: HashMap::new(),
            indices: Vec::new(),
        })
        .collect();
    for k in 0..n[2] as i64 {
        for j in 0..n[1] as i64 {
            for i in 0..n[0] as i64 {
                let c = at(i, j, k);
                if c == 0 {
                    continue;
                }
                let mesh = &mut meshes[c as usize - 1];
                for (d, corners) in FACES {
                    if at(i + d[0], j + d[1], k + d[2]) == c {
                        continue;
                    }
                    let ids: Vec<u32> = corners
                        .iter()
                        .map(|o| {
                            let key = [i + o[0], j + o[1], k + o[2]];
                            *mesh.index_of.entry(key).or_insert_with(|| {
                                mesh.points.push(corner_world(key));
                                (mesh.points.len() - 1) as u32
                            })
                        })
                        .collect();
                    mesh.indices.extend([ids[0], ids[1], ids[2], ids[0], ids[2], ids[3]]);
                }
            }
        }
    }
    let mut e = entity("heart", frame::WORLD, log_time_ns);
    for (class, m) in meshes.into_iter().enumerate() {
        if m.indices.is_empty() {
            continue;
        }
        e.triangles.push(TriangleListPrimitive {
            pose: Some(identity_pose()),
            points: m.points,
            color: Some(class_color(class, 0.35)),
            colors: Vec::new(),
            indices: m.indices,
        });
    }
    e
}

/// The scene at the start of an episode: everything earlier is deleted, then the heart, the
/// reference plane and the probe.
pub fn episode_scene(
    vol: &LabelVolume,
    reference: Option<&ProbePose>,
    geom: &SectorGeometry,
    cell_mm: f64,
    log_time_ns: u64,
) -> SceneUpdate {
    let mut entities = vec![heart_entity(vol, cell_mm, log_time_ns)];
    if let Some(r) = reference {
        entities.push(reference_plane_entity(geom, r, log_time_ns));
    }
    entities.push(probe_entity(log_time_ns));
    SceneUpdate {
        deletions: vec![SceneEntityDeletion {
            timestamp: Some(timestamp(log_time_ns)),
            r#type: scene_entity_deletion::Type::All as i32,
            id: String::new(),
        }],
        entities,
    }
}

/// The per-frame scene: the probe entity again (for viewers that join mid-episode); the writer
/// adds the frame's image ([`ImageMesh::entity`]).
pub fn frame_scene(log_time_ns: u64) -> SceneUpdate {
    SceneUpdate {
        deletions: Vec::new(),
        entities: vec![probe_entity(log_time_ns)],
    }
}

/// Set every timestamp of `update` (entities, deletions) to `log_time_ns`: a scene built before
/// its frame (the episode's) is written with the frame's log time.
pub(crate) fn set_timestamps(update: &mut SceneUpdate, log_time_ns: u64) {
    for e in &mut update.entities {
        e.timestamp = Some(timestamp(log_time_ns));
    }
    for d in &mut update.deletions {
        d.timestamp = Some(timestamp(log_time_ns));
    }
}

/// Rings (beyond the apex) of the image mesh.
pub const IMAGE_MESH_RINGS: usize = 63;
/// Vertices per ring of the image mesh (beams, edges included).
pub const IMAGE_MESH_BEAMS: usize = 64;

/// The B-mode sector as a triangle mesh in the `probe` frame (x-z plane, metres): an apex vertex
/// and [`IMAGE_MESH_RINGS`] rings of [`IMAGE_MESH_BEAMS`] vertices at even depth and angle steps,
/// each vertex coloured with the mean grey of the sector pixels around it (a box of about one
/// vertex spacing). The geometry is built once; [`ImageMesh::entity`] only averages the pixels.
#[derive(Debug, Clone)]
pub struct ImageMesh {
    geom: SectorGeometry,
    points: Vec<Point3>,
    indices: Vec<u32>,
    /// Per vertex, the range of its pixels in `taps`.
    tap_ranges: Vec<(u32, u32)>,
    /// Row-major pixel indices inside the sector.
    taps: Vec<u32>,
}

impl ImageMesh {
    pub fn new(geom: &SectorGeometry) -> Self {
        let (nr, nb) = (IMAGE_MESH_RINGS, IMAGE_MESH_BEAMS);
        let (d, h) = (geom.depth_mm, geom.half_angle_rad());
        let (w, ht) = (geom.width, geom.height);
        let inside: Vec<bool> = (0..ht * w).map(|p| geom.inside_pixel(p / w, p % w)).collect();
        // half-width of the averaging box: half the radial vertex spacing, in rows
        let k = ((ht as f64 / nr as f64) / 2.0).floor().max(0.0) as i64;
        let mut points = Vec::with_capacity(1 + nr * nb);
        let mut tap_ranges = Vec::with_capacity(points.capacity());
        let mut taps = Vec::new();
        let mut add = |x_mm: f64, z_mm: f64, points: &mut Vec<Point3>| {
            points.push(Point3 {
                x: x_mm / MM_PER_M,
                y: 0.0,
                z: z_mm / MM_PER_M,
            });
            let (row, col) = geom.probe_to_pixel(x_mm, z_mm);
            let (r0, c0) = (row.round() as i64, col.round() as i64);
            let start = taps.len() as u32;
            for radius in k.. {
                for i in r0 - radius..=r0 + radius {
                    for j in c0 - radius..=c0 + radius {
                        if i >= 0 && j >= 0 && (i as usize) < ht && (j as usize) < w {
                            let p = i as usize * w + j as usize;
                            if inside[p] {
                                taps.push(p as u32);
                            }
                        }
                    }
                }
                // a vertex on the sector's edge may have no inside pixel in its box: widen it
                if taps.len() as u32 > start || radius > (ht + w) as i64 {
                    break;
                }
            }
            tap_ranges.push((start, taps.len() as u32));
        };
        add(0.0, 0.0, &mut points);
        for i in 1..=nr {
            let r = d * i as f64 / nr as f64;
            for j in 0..nb {
                let a = -h + 2.0 * h * j as f64 / (nb - 1) as f64;
                add(r * a.sin(), r * a.cos(), &mut points);
            }
        }
        let v = |ring: usize, beam: usize| (1 + (ring - 1) * nb + beam) as u32;
        let mut indices = Vec::with_capacity(3 * ((nb - 1) + 2 * (nr - 1) * (nb - 1)));
        for j in 0..nb - 1 {
            indices.extend([0, v(1, j), v(1, j + 1)]);
        }
        for i in 1..nr {
            for j in 0..nb - 1 {
                let (a, b, c, e) = (v(i, j), v(i, j + 1), v(i + 1, j), v(i + 1, j + 1));
                indices.extend([a, c, e, a, e, b]);
            }
        }
        Self {
            geom: *geom,
            points,
            indices,
            tap_ranges,
            taps,
        }
    }

    pub fn geometry(&self) -> &SectorGeometry {
        &self.geom
    }

    /// Vertices of the mesh.
    pub fn vertices(&self) -> usize {
        self.points.len()
    }

    /// Triangles of the mesh.
    pub fn triangles(&self) -> usize {
        self.indices.len() / 3
    }

    /// Grey level in [0, 1] of every vertex for `image` (row-major mono8 of the mesh's geometry):
    /// the mean of its pixels, rounded to one of the image's 256 levels.
    pub fn grey(&self, image: &[u8]) -> Vec<f64> {
        self.tap_ranges
            .iter()
            .map(|&(a, b)| {
                let px = &self.taps[a as usize..b as usize];
                if px.is_empty() || image.len() != self.geom.width * self.geom.height {
                    return 0.0;
                }
                let sum: u32 = px.iter().map(|&p| u32::from(image[p as usize])).sum();
                // rounded to a grey level of the image: 256 distinct values compress well
                (sum as f64 / px.len() as f64).round() / 255.0
            })
            .collect()
    }

    /// The `us-image` entity of one frame: the mesh with per-vertex grey levels of `image`,
    /// opaque, frame-locked to `probe`.
    pub fn entity(&self, image: &[u8], log_time_ns: u64) -> SceneEntity {
        let colors = self
            .grey(image)
            .into_iter()
            .map(|g| Color { r: g, g, b: g, a: 1.0 })
            .collect();
        let mut e = entity(IMAGE_ID, frame::PROBE, log_time_ns);
        e.triangles.push(TriangleListPrimitive {
            pose: Some(identity_pose()),
            points: self.points.clone(),
            color: None,
            colors,
            indices: self.indices.clone(),
        });
        e
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::axis_aligned_affine;

    #[test]
    fn a_single_cell_has_six_faces_and_eight_corners() {
        let mut data = vec![0u8; 27];
        data[13] = 2; // LV at the centre voxel of a 3x3x3 volume
        let vol = LabelVolume::new([3, 3, 3], data, axis_aligned_affine([1.0; 3], [0.0; 3])).unwrap();
        let e = heart_entity(&vol, 1.0, 0);
        assert_eq!(e.triangles.len(), 1);
        let t = &e.triangles[0];
        assert_eq!(t.points.len(), 8);
        assert_eq!(t.indices.len(), 6 * 6);
        // corners at voxel 0.5 and 1.5 (mm) -> metres
        assert!(t
            .points
            .iter()
            .all(|p| (p.x - 0.0005).abs() < 1e-12 || (p.x - 0.0015).abs() < 1e-12));
        let mut s = episode_scene(&vol, None, &SectorGeometry::default(), 1.0, 5);
        assert_eq!(s.entities.len(), 2);
        set_timestamps(&mut s, 7_000_000_123);
        assert!(s.entities.iter().all(|e| e.timestamp == Some(timestamp(7_000_000_123))));
        assert_eq!(s.deletions[0].timestamp, Some(timestamp(7_000_000_123)));
        assert_eq!(frame_scene(5).entities[0].id, PROBE_ID);
    }

    #[test]
    fn the_image_mesh_covers_the_sector_with_the_image_greys() {
        let g = SectorGeometry::with_size(128, 128);
        let m = ImageMesh::new(&g);
        assert_eq!(m.vertices(), 1 + IMAGE_MESH_RINGS * IMAGE_MESH_BEAMS);
        assert_eq!(m.triangles(), (IMAGE_MESH_BEAMS - 1) * (1 + 2 * (IMAGE_MESH_RINGS - 1)));
        assert!(m.indices.iter().all(|&i| (i as usize) < m.vertices()));
        // every vertex in the sector (metres), the deepest ring at the full depth
        let d = g.depth_mm / MM_PER_M;
        for p in &m.points {
            let r = (p.x * p.x + p.z * p.z).sqrt();
            assert!(r <= d + 1e-12 && p.y == 0.0 && p.z >= 0.0);
            assert!(p.x.atan2(p.z).abs() <= g.half_angle_rad() + 1e-12);
        }
        assert!((m.points.last().unwrap().x - d * g.half_angle_rad().sin()).abs() < 1e-12);
        // a uniform image gives its grey everywhere (no black from outside the sector)
        let e = m.entity(&vec![200u8; 128 * 128], 9);
        let t = &e.triangles[0];
        assert_eq!(t.colors.len(), t.points.len());
        assert!(t
            .colors
            .iter()
            .all(|c| (c.r - 200.0 / 255.0).abs() < 1e-12 && c.a == 1.0));
        assert_eq!(
            (e.id.as_str(), e.frame_id.as_str(), e.frame_locked),
            (IMAGE_ID, frame::PROBE, true)
        );
        // left half bright, right half dark: the vertices follow the image side
        let img: Vec<u8> = (0..128 * 128).map(|p| if p % 128 < 64 { 255 } else { 0 }).collect();
        let grey = m.grey(&img);
        for (p, v) in m.points.iter().zip(&grey) {
            if p.x < -0.01 {
                assert_eq!(*v, 1.0);
            } else if p.x > 0.01 {
                assert_eq!(*v, 0.0);
            }
        }
    }
}

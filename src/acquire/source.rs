//! Where frames come from: the [`ImageSource`] trait (a B-mode frame for the probe's current
//! pose) and [`RenderSource`], the simulator's source that renders the label volume of the
//! episode with the B-mode renderer and also returns the ground-truth class map.

use crate::anatomy::to_class_map;
use crate::mdp::EnvVolume;
use crate::sim::{ProbePose, RenderConfig, Renderer, SectorGeometry, Slicer};
use anyhow::{bail, Context, Result};
use std::sync::Arc;

/// One frame: the mono8 B-mode image and, in simulation, the ground-truth class map.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub geometry: SectorGeometry,
    /// Row-major mono8 `H x W`, 0 outside the sector.
    pub image: Vec<u8>,
    /// Ground-truth class map (0 background, 1 + class id), when the source knows it.
    pub labels: Option<Vec<u8>>,
    /// The artifacts a simulated source rendered into the image (logged in `/dataset/sample`).
    pub artifacts: Option<crate::sim::Artifacts>,
    /// The cardiac phase the frame shows (resting cycle, 0 = end-diastole), when the source knows it.
    pub cardiac_phase: Option<f64>,
}

/// A source of B-mode frames.
pub trait ImageSource {
    /// Geometry of every frame.
    fn geometry(&self) -> SectorGeometry;
    /// The frame seen from `pose`, the robot's measured pose (a simulated source renders it; a
    /// real scanner would grab its latest frame and may ignore the pose).
    fn grab(&mut self, pose: &ProbePose) -> Result<Frame>;
    /// The time of the next grab on the loop's simulated clock (s): a simulated beating heart
    /// renders the phase of that time; a real scanner has its own clock and ignores it.
    fn set_time(&mut self, _t_s: f64) {}
}

/// Renders frames of one of a set of volumes: B-mode image (speckle realisation and artifacts
/// fixed per episode by the render seed, so speckle moves coherently with the probe) and the
/// nearest-neighbour label slice as the ground truth.
pub struct RenderSource {
    renderer: Renderer,
    slicer: Slicer,
    volumes: Arc<[EnvVolume]>,
    volume: usize,
    render_seed: u64,
    /// The beating heart's rate (volumes with a cine), and the phase of the next grab.
    heart: Option<crate::volume::cycle::HeartRate>,
    phase: Option<f64>,
    /// Render on libtorch's current thread count ([`RenderSource::on_libtorch_threads`]).
    libtorch_threads: bool,
}

impl RenderSource {
    pub fn new(geometry: SectorGeometry, render: RenderConfig, volumes: Arc<[EnvVolume]>) -> Result<Self> {
        if volumes.is_empty() {
            bail!("the render source has no volumes");
        }
        let renderer = Renderer::new(geometry, render).context("renderer")?;
        Ok(Self {
            renderer,
            slicer: Slicer::new(geometry),
            volumes,
            volume: 0,
            render_seed: 0,
            heart: None,
            phase: None,
            libtorch_threads: false,
        })
    }

    /// Render each frame on as many threads as libtorch runs now (its OpenMP team, which the
    /// segmenter of the frame before has just left spinning; `Renderer::set_threads`): the closed
    /// loop, whose perception and rendering take turns on the same cores. Same bytes either way.
    pub fn on_libtorch_threads(mut self) -> Self {
        self.libtorch_threads = true;
        self
    }

    /// Let the heart beat at `heart` (the volumes need their cines; without one a volume is still).
    pub fn with_heart_rate(mut self, heart: Option<crate::volume::cycle::HeartRate>) -> Self {
        self.heart = heart;
        self.phase = heart.map(|h| h.phase_at(0.0));
        self
    }

    /// Scan volume `index` with speckle/artifact seed `render_seed` from now on.
    pub fn select(&mut self, index: usize, render_seed: u64) -> Result<()> {
        if index >= self.volumes.len() {
            bail!("volume {index} out of range ({} volumes)", self.volumes.len());
        }
        self.volume = index;
        self.render_seed = render_seed;
        Ok(())
    }

    pub fn volumes(&self) -> &Arc<[EnvVolume]> {
        &self.volumes
    }

    pub fn render_config(&self) -> &RenderConfig {
        self.renderer.config()
    }
}

impl ImageSource for RenderSource {
    fn geometry(&self) -> SectorGeometry {
        *self.renderer.geometry()
    }

    fn grab(&mut self, pose: &ProbePose) -> Result<Frame> {
        let g = *self.renderer.geometry();
        let v = &self.volumes[self.volume];
        let phase = self.phase.filter(|_| v.cine.is_some());
        let vol = v.at_phase(phase);
        let mut image = vec![0u8; g.height * g.width];
        if self.libtorch_threads {
            self.renderer.set_threads(crate::util::threads());
        }
        let artifacts = self
            .renderer
            .render_with_artifacts(vol, pose, self.render_seed, &mut image);
        let mut labels = vec![0u8; g.height * g.width];
        self.slicer.slice_into(vol, pose, &mut labels);
        to_class_map(&mut labels);
        Ok(Frame {
            geometry: g,
            image,
            labels: Some(labels),
            artifacts: Some(artifacts),
            cardiac_phase: phase,
        })
    }

    fn set_time(&mut self, t_s: f64) {
        if let Some(h) = self.heart {
            self.phase = Some(h.phase_at(t_s));
        }
    }
}

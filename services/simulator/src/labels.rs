//! What every pixel of a frame shows: the labels of the scene's triangles (which building,
//! tree, walker part or vehicle each one draws) and the per-pixel label buffer a labelled render
//! fills (`Simulation::render_labelled`). For evaluation truth and diagnostics; `render` does
//! not use them.

use crate::agents::{Vehicle, Walker};
use crate::render::{push_box, Pattern, Tri, LABEL_GROUND, LABEL_SKY};
use crate::scene::{push_vehicle, push_walker, Object};
use crate::world::World;

/// The part of a walker a triangle belongs to (`SceneLabel`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum WalkerPart {
    Legs,
    Shirt,
    Head,
    Umbrella,
}

/// What a triangle of the scene shows: for diagnostics that need to know which object covers
/// a pixel (`Simulation::labelled_triangles`). Ids are `Building::id` / `Tree::id` (the
/// colliders' `user_data`, so `FrameTruth::occluder_id` names the same object); indices are
/// into `Simulation::distractors` and the vehicles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SceneLabel {
    BuildingWall { id: u32, passage: bool },
    BuildingRoof { id: u32, passage: bool },
    TreeTrunk { id: u32 },
    TreeCanopy { id: u32 },
    Target(WalkerPart),
    Distractor { index: usize, part: WalkerPart },
    Vehicle { index: usize },
}

impl SceneLabel {
    /// The target's body: its legs, shirt or head, not its umbrella (which hides the body from
    /// above, as an occluder does).
    pub fn is_target_body(&self) -> bool {
        matches!(self, SceneLabel::Target(p) if *p != WalkerPart::Umbrella)
    }

    /// Any part of a look-alike (a distractor walker).
    pub fn is_look_alike(&self) -> bool {
        matches!(self, SceneLabel::Distractor { .. })
    }
}

/// What one pixel of a labelled render shows (`Simulation::render_labelled`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PixelShows {
    Ground,
    Sky,
    Object(SceneLabel),
}

/// The label buffer of a labelled render: one id per pixel, row-major, and the table of the
/// objects the ids name. Reusable across frames.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LabelledPixels {
    width: usize,
    height: usize,
    pub(crate) ids: Vec<u16>,
    table: Vec<SceneLabel>,
    index: std::collections::HashMap<SceneLabel, u16>,
}

impl LabelledPixels {
    pub fn new() -> Self {
        Self::default()
    }

    /// Clears the buffer for a `width` x `height` image: every pixel the ground, no labels.
    pub(crate) fn prepare(&mut self, width: usize, height: usize) {
        self.width = width;
        self.height = height;
        self.ids.clear();
        self.ids.resize(width * height, LABEL_GROUND);
        self.table.clear();
        self.index.clear();
    }

    /// The id of `label`, 1.. (0 and `LABEL_SKY` are the ground and the sky). A scene has
    /// far fewer distinct labels than 65,534 (a few per object).
    pub(crate) fn id_of(&mut self, label: SceneLabel) -> u16 {
        if let Some(&id) = self.index.get(&label) {
            return id;
        }
        debug_assert!(self.table.len() + 1 < LABEL_SKY as usize, "too many labels");
        let id = (self.table.len() + 1).min(LABEL_SKY as usize - 1) as u16;
        self.table.push(label);
        self.index.insert(label, id);
        id
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// What pixel (u, v) shows; the sky outside the image.
    pub fn at(&self, u: usize, v: usize) -> PixelShows {
        if u >= self.width || v >= self.height {
            return PixelShows::Sky;
        }
        match self.ids[v * self.width + u] {
            LABEL_GROUND => PixelShows::Ground,
            LABEL_SKY => PixelShows::Sky,
            id => self
                .table
                .get(id as usize - 1)
                .map_or(PixelShows::Sky, |&l| PixelShows::Object(l)),
        }
    }

    /// Pixels that show the target's body (`SceneLabel::is_target_body`).
    pub fn target_pixels(&self) -> usize {
        self.count(SceneLabel::is_target_body)
    }

    /// Pixels that show a look-alike (`SceneLabel::is_look_alike`).
    pub fn look_alike_pixels(&self) -> usize {
        self.count(SceneLabel::is_look_alike)
    }

    /// Pixels that show an object `pred` accepts.
    pub fn count(&self, pred: impl Fn(&SceneLabel) -> bool) -> usize {
        let wanted: Vec<bool> = self.table.iter().map(&pred).collect();
        self.ids
            .iter()
            .filter(|&&id| {
                id != LABEL_GROUND
                    && id != LABEL_SKY
                    && wanted.get(id as usize - 1).copied().unwrap_or(false)
            })
            .count()
    }
}

/// Every triangle of the scene in its current state, each with the object it shows: the
/// static world's (`objects` of `static_tris`, built by `scene::build_static` from `world`),
/// then the target's, the distractors' and the vehicles' bodies, built by the helpers `render`
/// uses.
pub(crate) fn labelled_triangles(
    world: &World,
    objects: &[Object],
    static_tris: &[Tri],
    target: &Walker,
    distractors: &[Walker],
    vehicles: &[Vehicle],
) -> Vec<(SceneLabel, Tri)> {
    let box_tris = {
        let mut v = Vec::new();
        push_box(&mut v, [0.0; 3], [1.0; 3], 0.0, [0; 3], Pattern::Flat);
        v.len()
    };
    let mut out = Vec::with_capacity(static_tris.len());
    let nb = world.buildings.len();
    for (k, o) in objects.iter().enumerate() {
        let tris = &static_tris[o.start..o.end];
        if let Some(b) = world.buildings.get(k) {
            // The last quad (two triangles) is the roof.
            let roof = tris.len().saturating_sub(2);
            out.extend(tris.iter().enumerate().map(|(i, t)| {
                let (id, passage) = (b.id, b.passage);
                let label = if i >= roof {
                    SceneLabel::BuildingRoof { id, passage }
                } else {
                    SceneLabel::BuildingWall { id, passage }
                };
                (label, *t)
            }));
        } else if let Some(tree) = world.trees.get(k - nb) {
            // The trunk's box first, then the canopy.
            out.extend(tris.iter().enumerate().map(|(i, t)| {
                let label = if i < box_tris {
                    SceneLabel::TreeTrunk { id: tree.id }
                } else {
                    SceneLabel::TreeCanopy { id: tree.id }
                };
                (label, *t)
            }));
        }
    }
    let walker = |w: &Walker, label: &dyn Fn(WalkerPart) -> SceneLabel, out: &mut Vec<_>| {
        let mut tris = Vec::new();
        push_walker(&mut tris, w);
        // push_walker draws legs, shirt, head (one box each), then the umbrella.
        let parts = [WalkerPart::Legs, WalkerPart::Shirt, WalkerPart::Head];
        out.extend(tris.into_iter().enumerate().map(|(i, t)| {
            let part = parts
                .get(i / box_tris)
                .copied()
                .unwrap_or(WalkerPart::Umbrella);
            (label(part), t)
        }));
    };
    walker(target, &SceneLabel::Target, &mut out);
    for (index, d) in distractors.iter().enumerate() {
        walker(d, &|part| SceneLabel::Distractor { index, part }, &mut out);
    }
    for (index, v) in vehicles.iter().enumerate() {
        let mut tris = Vec::new();
        push_vehicle(&mut tris, v);
        out.extend(tris.into_iter().map(|t| (SceneLabel::Vehicle { index }, t)));
    }
    out
}

//! Worlds from a seed: rooms of four scene kinds with walls, materials, lighting and objects.

use std::ops::Range;

use lelan_data::batch::SampleRng;
use serde::{Deserialize, Serialize};

use crate::catalog::{Category, Colour, Finish};
use crate::geometry::{
    Material, Part, Pattern, Polyhedron, V2, V3, convex_hull, distance_to_polygon,
};

/// Height of the robot's body, metres: object parts entirely above it do not block it.
pub const BODY_TOP_M: f32 = 1.0;

/// The scene kinds of the paper's breakdown.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SceneKind {
    /// Open-plan office floor with desks, partitions and office furniture.
    Office,
    /// Large entrance hall with pillars, benches and vending machines.
    EntranceHall,
    /// Small home with living-room and bedroom furniture.
    Home,
    /// Outside: grass or pavement, hedges, buildings and sky.
    Outside,
}

impl SceneKind {
    /// Every kind.
    pub const ALL: [SceneKind; 4] = [
        SceneKind::Office,
        SceneKind::EntranceHall,
        SceneKind::Home,
        SceneKind::Outside,
    ];

    /// Name used on the command line and in tables.
    pub fn name(self) -> &'static str {
        match self {
            SceneKind::Office => "office",
            SceneKind::EntranceHall => "entrance_hall",
            SceneKind::Home => "home",
            SceneKind::Outside => "outside",
        }
    }

    /// The kind called `name` (as [`SceneKind::name`] writes it).
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }

    /// Categories that appear in this kind of scene, with relative frequencies.
    fn categories(self) -> &'static [(Category, u32)] {
        use Category::*;
        match self {
            SceneKind::Office => &[
                (Desk, 4),
                (OfficeChair, 4),
                (Chair, 2),
                (Monitor, 2),
                (PottedPlant, 3),
                (TrashCan, 3),
                (Bookshelf, 2),
                (Cabinet, 2),
                (FireExtinguisher, 2),
                (Door, 2),
                (Box, 2),
                (Lamp, 1),
                (Suitcase, 1),
                (Sofa, 1),
                (Table, 1),
                (VendingMachine, 1),
            ],
            SceneKind::EntranceHall => &[
                (Bench, 4),
                (VendingMachine, 2),
                (PottedPlant, 3),
                (TrashCan, 3),
                (Door, 3),
                (Sofa, 2),
                (TrafficCone, 2),
                (Suitcase, 3),
                (FireExtinguisher, 2),
                (Chair, 2),
                (Table, 1),
                (Box, 2),
                (Monitor, 1),
                (Bicycle, 1),
                (Lamp, 1),
            ],
            SceneKind::Home => &[
                (Sofa, 3),
                (Bed, 2),
                (Table, 3),
                (Chair, 4),
                (Fridge, 2),
                (Lamp, 3),
                (Bookshelf, 2),
                (PottedPlant, 3),
                (Box, 2),
                (Monitor, 2),
                (Cabinet, 2),
                (Suitcase, 2),
                (TrashCan, 1),
                (Door, 1),
                (Desk, 1),
            ],
            SceneKind::Outside => &[
                (Bench, 4),
                (TrafficCone, 4),
                (TrashCan, 3),
                (Bicycle, 3),
                (PottedPlant, 3),
                (FireHydrant, 3),
                (Suitcase, 2),
                (Box, 2),
                (Chair, 2),
                (Table, 2),
                (Lamp, 1),
                (VendingMachine, 1),
            ],
        }
    }
}

/// Which half of the world distribution a world is drawn from. Training and evaluation
/// worlds of the same seed are different worlds (the split is mixed into the generator's
/// seed), and evaluation worlds use only the held-out object variant (3), training worlds
/// only variants 0–2.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Split {
    /// Worlds that training data is filmed in.
    Train,
    /// Held-out worlds for closed-loop evaluation.
    Eval,
}

/// Light of a scene: one directional key light plus ambient light and a sky.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Lighting {
    /// Unit vector towards the key light (sun or ceiling lights), world frame.
    pub to_light: [f32; 3],
    /// Key light colour × intensity.
    pub key_rgb: [f32; 3],
    /// Ambient light colour × intensity.
    pub ambient_rgb: [f32; 3],
    /// Sky colour at the horizon (outside) — also the colour of what no ray hits.
    pub sky_horizon: [f32; 3],
    /// Sky colour straight up.
    pub sky_zenith: [f32; 3],
    /// Time of day, hours (outside; indoors it only tints the light).
    pub time_of_day_h: f32,
}

/// One object of a world.
#[derive(Debug, Clone)]
pub struct Object {
    /// Instance id in masks (1-based; 0 is structure).
    pub instance: u16,
    /// What it is.
    pub category: Category,
    /// Shape variant (0–2 training worlds, 3 evaluation worlds).
    pub variant: u8,
    /// Main colour.
    pub colour: Colour,
    /// Secondary colour (legs, frame, pot).
    pub secondary: Colour,
    /// Finish of the main surface.
    pub finish: Finish,
    /// Size relative to the category's usual size.
    pub scale: f32,
    /// Position of its local origin, world frame, metres.
    pub position_m: V2,
    /// Heading of its front (local x), radians counter-clockwise from world x.
    pub yaw_rad: f32,
    /// Parts in the local frame, already scaled.
    pub parts: Vec<Part>,
    /// Convex hull of the parts on the floor, local frame.
    pub footprint_local: Vec<V2>,
    /// Top of its highest part, metres.
    pub height_m: f32,
    /// Placed by an episode to block the way (not part of the generated scene).
    pub is_obstacle: bool,
}

impl Object {
    /// A plain red box `side_m` wide (box variant 0, 0.5 × 0.5 × 0.4 m, scaled) centred at
    /// `at`: the object of hand-built test scenes.
    pub fn red_box(at: V2, side_m: f32) -> Self {
        let mut o = Self::new(
            0,
            Category::Box,
            0,
            Colour::Red,
            Colour::Red,
            Finish::Plastic,
            side_m / 0.5,
        );
        o.position_m = at;
        o
    }

    /// A new object at the origin; place it with `position_m` / `yaw_rad`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        instance: u16,
        category: Category,
        variant: u8,
        colour: Colour,
        secondary: Colour,
        finish: Finish,
        scale: f32,
    ) -> Self {
        let parts: Vec<Part> = category
            .build(finish.material(colour), secondary, variant)
            .into_iter()
            .map(|mut p| {
                p.offset_m *= scale;
                p.shape = scale_shape(p.shape, scale);
                p
            })
            .collect();
        let vertices: Vec<V3> = parts.iter().flat_map(|p| p.vertices()).collect();
        // What the robot's body can touch: parts that reach below its top (a lamp's shade
        // or a monitor's screen hangs above it).
        let low: Vec<V2> = parts
            .iter()
            .map(|p| p.vertices())
            .filter(|v| v.iter().any(|v| v.z < BODY_TOP_M))
            .flatten()
            .map(|v| V2::new(v.x, v.y))
            .collect();
        let footprint_local = convex_hull(&low);
        let height_m = vertices.iter().map(|v| v.z).fold(0.0, f32::max);
        Self {
            instance,
            category,
            variant,
            colour,
            secondary,
            finish,
            scale,
            position_m: V2::zeros(),
            yaw_rad: 0.0,
            parts,
            footprint_local,
            height_m,
            is_obstacle: false,
        }
    }

    /// Footprint polygon, world frame (counter-clockwise).
    pub fn footprint(&self) -> Vec<V2> {
        let (s, c) = self.yaw_rad.sin_cos();
        self.footprint_local
            .iter()
            .map(|p| self.position_m + V2::new(c * p.x - s * p.y, s * p.x + c * p.y))
            .collect()
    }

    /// Radius of the smallest origin-centred circle around the footprint, metres.
    pub fn radius_m(&self) -> f32 {
        self.footprint_local
            .iter()
            .map(|p| p.norm())
            .fold(0.0, f32::max)
    }

    /// Extent behind the origin (towards local −x), metres: how far the back reaches.
    fn back_m(&self) -> f32 {
        -self.footprint_local.iter().map(|p| p.x).fold(0.0, f32::min)
    }

    /// Footprint centre, world frame.
    pub fn centre_m(&self) -> V2 {
        let f = self.footprint();
        f.iter().fold(V2::zeros(), |s, p| s + p) / f.len().max(1) as f32
    }

    fn polyhedra(&self) -> Vec<Polyhedron> {
        let at = V3::new(self.position_m.x, self.position_m.y, 0.0);
        self.parts
            .iter()
            .map(|p| Polyhedron::from_part(p, self.yaw_rad, at, self.instance))
            .collect()
    }
}

fn scale_shape(shape: crate::geometry::Shape, k: f32) -> crate::geometry::Shape {
    use crate::geometry::Shape;
    match shape {
        Shape::Cuboid { half_m } => Shape::Cuboid {
            half_m: half_m.map(|h| h * k),
        },
        Shape::Frustum {
            sides,
            bottom_radius_m,
            top_radius_m,
            half_height_m,
        } => Shape::Frustum {
            sides,
            bottom_radius_m: bottom_radius_m * k,
            top_radius_m: top_radius_m * k,
            half_height_m: half_height_m * k,
        },
    }
}

/// A wall, partition, pillar, hedge or building: structure that blocks the robot.
#[derive(Debug, Clone)]
pub struct Wall {
    /// Its box, world frame.
    pub part: Part,
    /// Footprint polygon, world frame.
    pub footprint: Vec<V2>,
}

/// A generated world: floor, walls, objects, light.
#[derive(Debug, Clone)]
pub struct World {
    /// The seed it was generated from.
    pub seed: u64,
    /// Training or evaluation distribution.
    pub split: Split,
    /// Scene kind.
    pub kind: SceneKind,
    /// South-west corner of the walkable area, metres.
    pub min_m: V2,
    /// North-east corner of the walkable area, metres.
    pub max_m: V2,
    /// Ceiling height (indoors), metres.
    pub ceiling_m: Option<f32>,
    /// Floor look.
    pub floor: Material,
    /// Ceiling look.
    pub ceiling: Material,
    /// Structure.
    pub walls: Vec<Wall>,
    /// Objects, instance `i + 1` at index `i`.
    pub objects: Vec<Object>,
    /// Light.
    pub lighting: Lighting,
    polys: Vec<Polyhedron>,
    object_polys: Vec<Range<usize>>,
}

/// Mixes the split into the seed (SplitMix64 of both), so the two splits never share a world.
fn world_rng(seed: u64, split: Split, kind: SceneKind) -> SampleRng {
    let tag = match split {
        Split::Train => 0x7472_6169_6e00_0000u64,
        Split::Eval => 0x6576_616c_0000_0000u64,
    } ^ (kind as u64) << 8;
    let mut r = SampleRng(seed ^ tag);
    let _ = r.next_u64();
    SampleRng(r.next_u64())
}

fn uniform(rng: &mut SampleRng, lo: f32, hi: f32) -> f32 {
    lo + (hi - lo) * rng.uniform() as f32
}

fn pick<T: Copy>(rng: &mut SampleRng, items: &[T]) -> T {
    items[rng.below(items.len())]
}

fn tint(c: [f32; 3], k: f32) -> [f32; 3] {
    c.map(|v| (v * k).clamp(0.0, 1.0))
}

impl World {
    /// The world of `kind` for `seed` in `split`: same arguments, same world.
    pub fn generate(seed: u64, split: Split, kind: SceneKind) -> Self {
        let mut rng = world_rng(seed, split, kind);
        let (w, d, ceiling_m) = match kind {
            SceneKind::Office => (
                uniform(&mut rng, 10.0, 14.0),
                uniform(&mut rng, 8.0, 11.0),
                Some(2.8),
            ),
            SceneKind::EntranceHall => (
                uniform(&mut rng, 12.0, 17.0),
                uniform(&mut rng, 10.0, 13.0),
                Some(4.0),
            ),
            SceneKind::Home => (
                uniform(&mut rng, 6.5, 9.0),
                uniform(&mut rng, 5.5, 7.5),
                Some(2.6),
            ),
            SceneKind::Outside => (
                uniform(&mut rng, 16.0, 22.0),
                uniform(&mut rng, 14.0, 19.0),
                None,
            ),
        };
        let (min_m, max_m) = (V2::new(-w / 2.0, -d / 2.0), V2::new(w / 2.0, d / 2.0));
        let floor = match kind {
            SceneKind::Office => {
                if rng.uniform() < 0.5 {
                    Material {
                        albedo: pick(
                            &mut rng,
                            &[[0.35, 0.37, 0.42], [0.28, 0.32, 0.45], [0.45, 0.42, 0.38]],
                        ),
                        pattern: Pattern::Noise {
                            scale_m: 0.04,
                            amount: 0.12,
                        },
                    }
                } else {
                    Material {
                        albedo: pick(&mut rng, &[[0.75, 0.74, 0.70], [0.62, 0.62, 0.64]]),
                        pattern: Pattern::Tiles { size_m: 0.6 },
                    }
                }
            }
            SceneKind::EntranceHall => Material {
                albedo: pick(
                    &mut rng,
                    &[[0.80, 0.76, 0.68], [0.66, 0.66, 0.68], [0.55, 0.50, 0.45]],
                ),
                pattern: if rng.uniform() < 0.6 {
                    Pattern::Tiles { size_m: 1.0 }
                } else {
                    Pattern::Checker { size_m: 0.8 }
                },
            },
            SceneKind::Home => {
                if rng.uniform() < 0.7 {
                    Material {
                        albedo: pick(
                            &mut rng,
                            &[[0.62, 0.45, 0.28], [0.72, 0.58, 0.40], [0.45, 0.32, 0.22]],
                        ),
                        pattern: Pattern::Planks { width_m: 0.18 },
                    }
                } else {
                    Material {
                        albedo: [0.82, 0.80, 0.76],
                        pattern: Pattern::Tiles { size_m: 0.4 },
                    }
                }
            }
            SceneKind::Outside => {
                if rng.uniform() < 0.5 {
                    Material {
                        albedo: [0.30, 0.52, 0.22],
                        pattern: Pattern::Noise {
                            scale_m: 0.25,
                            amount: 0.25,
                        },
                    }
                } else {
                    Material {
                        albedo: [0.58, 0.57, 0.55],
                        pattern: Pattern::Tiles { size_m: 0.5 },
                    }
                }
            }
        };
        let wall_material = match kind {
            SceneKind::Outside => Material {
                albedo: [0.18, 0.40, 0.16],
                pattern: Pattern::Noise {
                    scale_m: 0.08,
                    amount: 0.3,
                },
            },
            _ => Material {
                albedo: pick(
                    &mut rng,
                    &[
                        [0.90, 0.89, 0.86],
                        [0.82, 0.84, 0.86],
                        [0.88, 0.82, 0.70],
                        [0.75, 0.82, 0.78],
                        [0.86, 0.76, 0.74],
                    ],
                ),
                pattern: Pattern::Noise {
                    scale_m: 0.3,
                    amount: 0.04,
                },
            },
        };
        let ceiling = Material {
            albedo: [0.93, 0.93, 0.92],
            pattern: Pattern::Tiles { size_m: 0.6 },
        };
        let wall_h = ceiling_m.unwrap_or(1.1);
        let t = 0.2;
        let mut walls = Vec::new();
        let add_box =
            |walls: &mut Vec<Wall>, x0: f32, y0: f32, x1: f32, y1: f32, h: f32, m: Material| {
                let part = Part::cuboid(
                    [(x0 + x1) / 2.0, (y0 + y1) / 2.0, 0.0],
                    [x1 - x0, y1 - y0, h],
                    m,
                );
                let footprint = vec![
                    V2::new(x0, y0),
                    V2::new(x1, y0),
                    V2::new(x1, y1),
                    V2::new(x0, y1),
                ];
                walls.push(Wall { part, footprint });
            };
        let (x0, y0, x1, y1) = (min_m.x, min_m.y, max_m.x, max_m.y);
        add_box(
            &mut walls,
            x0 - t,
            y0 - t,
            x1 + t,
            y0,
            wall_h,
            wall_material,
        );
        add_box(
            &mut walls,
            x0 - t,
            y1,
            x1 + t,
            y1 + t,
            wall_h,
            wall_material,
        );
        add_box(&mut walls, x0 - t, y0, x0, y1, wall_h, wall_material);
        add_box(&mut walls, x1, y0, x1 + t, y1, wall_h, wall_material);
        match kind {
            SceneKind::Office => {
                // One partition from the south wall, leaving the north part open.
                let x = uniform(&mut rng, x0 + w * 0.3, x1 - w * 0.3);
                let len = d * uniform(&mut rng, 0.3, 0.45);
                add_box(
                    &mut walls,
                    x - 0.05,
                    y0,
                    x + 0.05,
                    y0 + len,
                    1.6,
                    Material::plain([0.55, 0.58, 0.62]),
                );
            }
            SceneKind::EntranceHall => {
                let n = 2 + rng.below(3);
                for k in 0..n {
                    let x = x0 + w * (k as f32 + 1.0) / (n as f32 + 1.0);
                    let y = if k % 2 == 0 {
                        y0 + d * 0.3
                    } else {
                        y1 - d * 0.3
                    };
                    add_box(
                        &mut walls,
                        x - 0.25,
                        y - 0.25,
                        x + 0.25,
                        y + 0.25,
                        wall_h,
                        wall_material,
                    );
                }
            }
            SceneKind::Home => {
                // A wall across the room with a 1.2 m doorway.
                let x = uniform(&mut rng, x0 + w * 0.55, x1 - w * 0.2);
                let gap = uniform(&mut rng, y0 + 1.0, y1 - 2.2);
                add_box(
                    &mut walls,
                    x - 0.06,
                    y0,
                    x + 0.06,
                    gap,
                    wall_h,
                    wall_material,
                );
                add_box(
                    &mut walls,
                    x - 0.06,
                    gap + 1.2,
                    x + 0.06,
                    y1,
                    wall_h,
                    wall_material,
                );
            }
            SceneKind::Outside => {
                // Buildings beyond the hedges, to give the horizon some structure.
                let brick = Material {
                    albedo: pick(
                        &mut rng,
                        &[[0.62, 0.32, 0.24], [0.70, 0.66, 0.58], [0.55, 0.55, 0.58]],
                    ),
                    pattern: Pattern::Brick,
                };
                let mut x = x0 - 2.0;
                while x < x1 + 2.0 {
                    let bw = uniform(&mut rng, 4.0, 9.0);
                    let h = uniform(&mut rng, 4.0, 12.0);
                    add_box(&mut walls, x, y1 + 3.0, x + bw - 0.5, y1 + 9.0, h, brick);
                    x += bw;
                }
            }
        }

        let lighting = lighting(&mut rng, kind);
        let mut world = World {
            seed,
            split,
            kind,
            min_m,
            max_m,
            ceiling_m,
            floor,
            ceiling,
            walls,
            objects: Vec::new(),
            lighting,
            polys: Vec::new(),
            object_polys: Vec::new(),
        };
        let count = match kind {
            SceneKind::Office => 14 + rng.below(8),
            SceneKind::EntranceHall => 12 + rng.below(8),
            SceneKind::Home => 10 + rng.below(6),
            SceneKind::Outside => 10 + rng.below(7),
        };
        let table = kind.categories();
        let total: u32 = table.iter().map(|c| c.1).sum();
        for _ in 0..count {
            // A third of the time, repeat a category already present: a distractor that
            // prompts must tell apart by colour, size or relation.
            let category = if !world.objects.is_empty() && rng.uniform() < 0.33 {
                world.objects[rng.below(world.objects.len())].category
            } else {
                let mut r = rng.below(total as usize) as u32;
                let mut chosen = table[0].0;
                for &(c, f) in table {
                    if r < f {
                        chosen = c;
                        break;
                    }
                    r -= f;
                }
                chosen
            };
            let object = random_object(
                &mut rng,
                category,
                split,
                world.objects.len() as u16 + 1,
                &world.objects,
            );
            if let Some(object) = world.place(&mut rng, object) {
                world.objects.push(object);
            }
        }
        world.rebuild();
        world
    }

    /// An empty rectangular room (plain grey floor, white walls 0.2 m thick outside the
    /// rectangle, a ceiling if `ceiling_m` is given, light straight from above): a scene whose
    /// depth has closed forms, for tests and hand-built episodes.
    pub fn room(min_m: V2, max_m: V2, ceiling_m: Option<f32>) -> Self {
        let wall = Material::plain([0.9, 0.9, 0.9]);
        let h = ceiling_m.unwrap_or(1.5);
        let t = 0.2;
        let (x0, y0, x1, y1) = (min_m.x, min_m.y, max_m.x, max_m.y);
        let walls = [
            (x0 - t, y0 - t, x1 + t, y0),
            (x0 - t, y1, x1 + t, y1 + t),
            (x0 - t, y0, x0, y1),
            (x1, y0, x1 + t, y1),
        ]
        .into_iter()
        .map(|(a, b, c, d)| Wall {
            part: Part::cuboid([(a + c) / 2.0, (b + d) / 2.0, 0.0], [c - a, d - b, h], wall),
            footprint: vec![V2::new(a, b), V2::new(c, b), V2::new(c, d), V2::new(a, d)],
        })
        .collect();
        let mut world = World {
            seed: 0,
            split: Split::Eval,
            kind: SceneKind::Home,
            min_m,
            max_m,
            ceiling_m,
            floor: Material::plain([0.5, 0.5, 0.5]),
            ceiling: Material::plain([0.9, 0.9, 0.9]),
            walls,
            objects: Vec::new(),
            lighting: Lighting {
                to_light: [0.0, 0.0, 1.0],
                key_rgb: [0.6; 3],
                ambient_rgb: [0.4; 3],
                sky_horizon: [0.7, 0.8, 0.9],
                sky_zenith: [0.3, 0.5, 0.9],
                time_of_day_h: 12.0,
            },
            polys: Vec::new(),
            object_polys: Vec::new(),
        };
        world.rebuild();
        world
    }

    /// Polyhedra to render: structure first, then objects.
    pub fn polyhedra(&self) -> &[Polyhedron] {
        &self.polys
    }

    /// The object with this instance id.
    pub fn object(&self, instance: u16) -> Option<&Object> {
        self.objects.get((instance as usize).checked_sub(1)?)
    }

    /// Moves object `instance` (dynamic episodes) and updates what is rendered.
    pub fn set_object_pose(&mut self, instance: u16, position_m: V2, yaw_rad: f32) {
        let i = instance as usize - 1;
        self.objects[i].position_m = position_m;
        self.objects[i].yaw_rad = yaw_rad;
        let range = self.object_polys[i].clone();
        for (slot, poly) in self.polys[range]
            .iter_mut()
            .zip(self.objects[i].polyhedra())
        {
            *slot = poly;
        }
    }

    /// Adds an object (an episode's obstacle) at its pose; returns its instance id.
    pub fn add_object(&mut self, mut object: Object) -> u16 {
        object.instance = self.objects.len() as u16 + 1;
        self.objects.push(object);
        self.rebuild();
        self.objects.len() as u16
    }

    fn rebuild(&mut self) {
        self.polys = self
            .walls
            .iter()
            .map(|w| Polyhedron::from_part(&w.part, 0.0, V3::zeros(), 0))
            .collect();
        self.object_polys.clear();
        for o in &self.objects {
            let start = self.polys.len();
            self.polys.extend(o.polyhedra());
            self.object_polys.push(start..self.polys.len());
        }
    }

    /// Distance from a ground point to the nearest wall or object footprint (0 inside),
    /// with the instance hit (`None` for structure), ignoring instance `skip`.
    pub fn clearance(&self, p: V2, skip: Option<u16>) -> (f32, Option<u16>) {
        let mut best = (f32::INFINITY, None);
        for w in &self.walls {
            let d = distance_to_polygon(p, &w.footprint);
            if d < best.0 {
                best = (d, None);
            }
        }
        for o in &self.objects {
            if Some(o.instance) == skip {
                continue;
            }
            if (p - o.position_m).norm() - o.radius_m() > best.0 {
                continue;
            }
            let d = distance_to_polygon(p, &o.footprint());
            if d < best.0 {
                best = (d, Some(o.instance));
            }
        }
        best
    }

    /// A random pose whose point has `clearance_m` to everything (the room's centre if 500
    /// tries find none).
    pub fn random_free_pose(
        &self,
        rng: &mut SampleRng,
        clearance_m: f32,
    ) -> crate::geometry::Pose2 {
        for _ in 0..500 {
            let p = V2::new(
                uniform(rng, self.min_m.x, self.max_m.x),
                uniform(rng, self.min_m.y, self.max_m.y),
            );
            if self.inside(p) && self.clearance(p, None).0 >= clearance_m {
                return crate::geometry::Pose2::new(
                    p.x,
                    p.y,
                    uniform(rng, -std::f32::consts::PI, std::f32::consts::PI),
                );
            }
        }
        let c = (self.min_m + self.max_m) / 2.0;
        crate::geometry::Pose2::new(c.x, c.y, 0.0)
    }

    /// Whether `p` lies inside the walkable rectangle.
    pub fn inside(&self, p: V2) -> bool {
        p.x > self.min_m.x && p.y > self.min_m.y && p.x < self.max_m.x && p.y < self.max_m.y
    }

    /// Tries to place `object` without crowding the others; `None` after 200 failed tries.
    fn place(&self, rng: &mut SampleRng, mut object: Object) -> Option<Object> {
        let r = object.radius_m();
        let gap = 0.55; // a 0.4 m robot fits between any two objects
        for _ in 0..200 {
            if object.category.info().against_wall {
                let side = rng.below(4);
                let back = object.back_m() + 0.005;
                let (lo, hi) = match side {
                    0 | 1 => (self.min_m.x + r + 0.2, self.max_m.x - r - 0.2),
                    _ => (self.min_m.y + r + 0.2, self.max_m.y - r - 0.2),
                };
                if lo >= hi {
                    continue;
                }
                let s = uniform(rng, lo, hi);
                let (pos, yaw) = match side {
                    0 => (V2::new(s, self.min_m.y + back), std::f32::consts::FRAC_PI_2),
                    1 => (
                        V2::new(s, self.max_m.y - back),
                        -std::f32::consts::FRAC_PI_2,
                    ),
                    2 => (V2::new(self.min_m.x + back, s), 0.0),
                    _ => (V2::new(self.max_m.x - back, s), std::f32::consts::PI),
                };
                object.position_m = pos;
                object.yaw_rad = yaw;
            } else {
                object.position_m = V2::new(
                    uniform(rng, self.min_m.x + r + gap, self.max_m.x - r - gap),
                    uniform(rng, self.min_m.y + r + gap, self.max_m.y - r - gap),
                );
                object.yaw_rad = uniform(rng, -std::f32::consts::PI, std::f32::consts::PI);
            }
            let footprint = object.footprint();
            let crowded = self.objects.iter().any(|o| {
                (o.position_m - object.position_m).norm() < o.radius_m() + r + gap
                    && polygon_gap(&footprint, &o.footprint()) < gap
            });
            // Interior walls only: the boundary walls are what wall objects lean on.
            let blocked = self
                .walls
                .iter()
                .skip(4)
                .any(|w| polygon_gap(&footprint, &w.footprint) < gap);
            if !crowded && !blocked {
                return Some(object);
            }
        }
        None
    }
}

/// Smallest distance between two convex polygons (0 if they overlap), metres.
pub fn polygon_gap(a: &[V2], b: &[V2]) -> f32 {
    // Crossing edges (two boxes overlapping like a plus sign) have no vertex inside the other.
    for i in 0..a.len() {
        for j in 0..b.len() {
            if segments_cross(a[i], a[(i + 1) % a.len()], b[j], b[(j + 1) % b.len()]) {
                return 0.0;
            }
        }
    }
    let mut best = f32::INFINITY;
    for p in a {
        best = best.min(distance_to_polygon(*p, b));
    }
    for p in b {
        best = best.min(distance_to_polygon(*p, a));
    }
    best
}

fn segments_cross(a: V2, b: V2, c: V2, d: V2) -> bool {
    let side = |p: V2, q: V2, r: V2| (q - p).perp(&(r - p));
    let (d1, d2) = (side(c, d, a), side(c, d, b));
    let (d3, d4) = (side(a, b, c), side(a, b, d));
    d1 * d2 < 0.0 && d3 * d4 < 0.0
}

/// The shape variant evaluation worlds use for every category; training worlds draw from the
/// variants below it, so held-out episodes show shapes no training walk did.
pub const HELD_OUT_VARIANT: u8 = 3;

/// A random instance of `category` whose colour differs from those already present most of
/// the time (a same-colour duplicate is kept a fifth of the time: relation prompts need it).
fn random_object(
    rng: &mut SampleRng,
    category: Category,
    split: Split,
    instance: u16,
    others: &[Object],
) -> Object {
    let info = category.info();
    let taken: Vec<Colour> = others
        .iter()
        .filter(|o| o.category == category)
        .map(|o| o.colour)
        .collect();
    let mut colour = pick(rng, info.colours);
    if taken.contains(&colour) && rng.uniform() > 0.2 {
        let free: Vec<Colour> = info
            .colours
            .iter()
            .copied()
            .filter(|c| !taken.contains(c))
            .collect();
        if !free.is_empty() {
            colour = pick(rng, &free);
        }
    }
    let mut secondary = pick(rng, info.secondary);
    if secondary == colour && info.secondary.len() > 1 {
        secondary = pick(rng, info.secondary);
    }
    let finish = pick(rng, info.finishes);
    let variant = match split {
        Split::Train => rng.below(HELD_OUT_VARIANT as usize) as u8,
        Split::Eval => HELD_OUT_VARIANT,
    };
    let scale = uniform(rng, 0.85, 1.2);
    Object::new(
        instance, category, variant, colour, secondary, finish, scale,
    )
}

fn lighting(rng: &mut SampleRng, kind: SceneKind) -> Lighting {
    let azimuth = uniform(rng, 0.0, std::f32::consts::TAU);
    let time_of_day_h = uniform(rng, 7.0, 19.0);
    let day = ((time_of_day_h - 6.0) / 14.0 * std::f32::consts::PI)
        .sin()
        .max(0.05);
    let (elevation, key, ambient, horizon, zenith) = match kind {
        SceneKind::Outside => {
            let warm = 1.0 - day;
            let key = [1.0, 0.95 - 0.2 * warm, 0.85 - 0.4 * warm].map(|c| c * (0.45 + 0.45 * day));
            let ambient = [0.42, 0.45, 0.52].map(|c| c * (0.6 + 0.4 * day));
            (
                (10.0 + 60.0 * day).to_radians(),
                key,
                ambient,
                tint(
                    [0.85, 0.80 - 0.1 * warm, 0.75 - 0.25 * warm],
                    0.8 + 0.2 * day,
                ),
                tint([0.35, 0.55, 0.90], 0.6 + 0.4 * day),
            )
        }
        _ => {
            let k = uniform(rng, 0.45, 0.65);
            let warm = uniform(rng, -0.05, 0.08);
            (
                uniform(rng, 50.0, 80.0).to_radians(),
                [k * (1.0 + warm), k, k * (1.0 - warm)],
                [0.45, 0.45, 0.47].map(|c| c * uniform(rng, 0.85, 1.1)),
                [0.6, 0.6, 0.6],
                [0.6, 0.6, 0.6],
            )
        }
    };
    let to_light = [
        elevation.cos() * azimuth.cos(),
        elevation.cos() * azimuth.sin(),
        elevation.sin(),
    ];
    Lighting {
        to_light,
        key_rgb: key,
        ambient_rgb: ambient,
        sky_horizon: horizon,
        sky_zenith: zenith,
        time_of_day_h,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn worlds_are_deterministic_and_splits_differ() {
        for kind in SceneKind::ALL {
            let a = World::generate(7, Split::Train, kind);
            let b = World::generate(7, Split::Train, kind);
            let c = World::generate(7, Split::Eval, kind);
            assert_eq!(a.objects.len(), b.objects.len());
            for (x, y) in a.objects.iter().zip(&b.objects) {
                assert_eq!(
                    (x.category, x.colour, x.position_m),
                    (y.category, y.colour, y.position_m)
                );
            }
            assert!(
                a.objects.len() >= 8,
                "{kind:?}: {} objects",
                a.objects.len()
            );
            assert!(a.objects.iter().all(|o| o.variant < 3));
            assert!(c.objects.iter().all(|o| o.variant == 3));
            assert_ne!(a.min_m, c.min_m);
        }
    }

    #[test]
    fn objects_leave_room_for_the_robot() {
        for seed in 0..10 {
            let w = World::generate(seed, Split::Train, SceneKind::Office);
            for (i, a) in w.objects.iter().enumerate() {
                for b in &w.objects[i + 1..] {
                    let gap = polygon_gap(&a.footprint(), &b.footprint());
                    assert!(
                        gap >= 0.5,
                        "seed {seed}: {:?} and {:?} are {gap} m apart",
                        a.category,
                        b.category
                    );
                }
            }
        }
    }
}

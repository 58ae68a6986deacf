//! Prompts from a grammar, in the paper's categories: simple, noisy (synonyms, extra or wrong
//! adjectives, implicit descriptions, long prompts) and multiple objects (relations).
//!
//! Templates come in two disjoint sets, one for training data and one for evaluation
//! ([`templates`]); a labeler that writes training prompts must not use the evaluation set.

use lelan_data::batch::SampleRng;
use serde::{Deserialize, Serialize};

use crate::catalog::Colour;
use crate::geometry::Pose2;
use crate::world::{Object, Split, World};

/// The paper's prompt categories.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PromptKind {
    /// "go to the red chair": the object's noun and what tells it apart.
    Simple,
    /// Synonyms, extra or wrong adjectives, implicit descriptions, long prompts.
    Noisy,
    /// The target among similar objects, named by a relation to another object or the robot.
    Multiple,
}

impl PromptKind {
    /// Every kind.
    pub const ALL: [PromptKind; 3] = [PromptKind::Simple, PromptKind::Noisy, PromptKind::Multiple];

    /// Name used in tables.
    pub fn name(self) -> &'static str {
        match self {
            PromptKind::Simple => "simple",
            PromptKind::Noisy => "noisy",
            PromptKind::Multiple => "multiple objects",
        }
    }

    /// Name on the command line and in file names: `simple`, `noisy`, `multiple`.
    pub fn slug(self) -> &'static str {
        match self {
            PromptKind::Simple => "simple",
            PromptKind::Noisy => "noisy",
            PromptKind::Multiple => "multiple",
        }
    }

    /// The kind whose [`slug`](Self::slug) or [`name`](Self::name) is `name`.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL
            .into_iter()
            .find(|k| k.slug() == name || k.name() == name)
    }
}

/// A generated prompt and what it refers to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Prompt {
    /// The words.
    pub text: String,
    /// Its category.
    pub kind: PromptKind,
    /// The instance it refers to.
    pub target: u16,
}

/// Sentence templates of a split: `(go-to templates, long templates, implicit templates)`;
/// `{}` is where the description goes.
pub fn templates(
    split: Split,
) -> (
    &'static [&'static str],
    &'static [&'static str],
    &'static [&'static str],
) {
    match split {
        Split::Train => (
            &[
                "go to the {}",
                "move to the {}",
                "navigate to the {}",
                "approach the {}",
                "get to the {}",
            ],
            &[
                "please go over to the {} that is in this room",
                "i want you to move to the {} as soon as you can",
                "can you navigate all the way to the {} please",
            ],
            &["go to {}", "find {}"],
        ),
        Split::Eval => (
            &lelan_data::label::instruct::EVALUATION_WORDINGS,
            &[
                "could you please head over to the {} over there, thank you",
                "i would like you to drive up to the {} right now",
                "hello robot, take me to the {} in front of us",
            ],
            &["head to {}", "take me to {}"],
        ),
    }
}

fn fill(template: &str, description: &str) -> String {
    template.replacen("{}", description, 1)
}

fn pick<'a>(rng: &mut SampleRng, items: &[&'a str]) -> &'a str {
    items[rng.below(items.len())]
}

/// "red chair" or "white and grey chair": colour words and the noun.
pub fn colour_noun(object: &Object, two_tone: bool) -> String {
    let noun = object.category.info().noun;
    if two_tone && object.secondary != object.colour {
        format!(
            "{} and {} {noun}",
            object.colour.word(),
            object.secondary.word()
        )
    } else {
        format!("{} {noun}", object.colour.word())
    }
}

/// The plain prompt for `target`: its colour and noun ("red chair") in the split's first
/// go-to template, when no other object of its kind shares its colour; `None` otherwise. What
/// a multiple-object prompt would be if the scene let a simple one name the target.
pub fn colour_prompt(world: &World, target: u16) -> Option<String> {
    let object = world.object(target)?;
    if peers(world, object)
        .iter()
        .any(|p| p.colour == object.colour)
    {
        return None;
    }
    let (go, _, _) = templates(world.split);
    Some(fill(go.first()?, &colour_noun(object, false)))
}

/// The noun-only prompt for `target` ("chair") in the split's first go-to template: what a
/// multiple-object prompt says of its target without the relation that singles it out.
pub fn noun_prompt(world: &World, target: u16) -> Option<String> {
    let object = world.object(target)?;
    let (go, _, _) = templates(world.split);
    Some(fill(go.first()?, object.category.info().noun))
}

/// Objects of the target's category other than the target.
fn peers<'a>(world: &'a World, target: &Object) -> Vec<&'a Object> {
    world
        .objects
        .iter()
        .filter(|o| {
            o.category == target.category && o.instance != target.instance && !o.is_obstacle
        })
        .collect()
}

/// A prompt of `kind` for `target`, as seen by a robot at `observer`; `None` when this kind
/// cannot name the target unambiguously in this world (simple prompts need a colour no peer
/// shares; multiple-object prompts need a peer).
pub fn generate(
    world: &World,
    target: u16,
    kind: PromptKind,
    observer: &Pose2,
    rng: &mut SampleRng,
) -> Option<Prompt> {
    let object = world.object(target)?;
    let peers = peers(world, object);
    let colour_unique = peers.iter().all(|p| p.colour != object.colour);
    let (go, long, implicit) = templates(world.split);
    let info = object.category.info();
    let text = match kind {
        PromptKind::Simple => {
            if !colour_unique {
                return None;
            }
            fill(pick(rng, go), &colour_noun(object, rng.uniform() < 0.3))
        }
        PromptKind::Noisy => {
            if !colour_unique {
                return None;
            }
            let mut options: Vec<u8> = vec![1, 4];
            if !info.synonyms.is_empty() {
                options.push(0);
            }
            if peers.is_empty() {
                options.push(2);
            }
            let phrase = info.implicit.iter().copied().find(|phrase| {
                world
                    .objects
                    .iter()
                    .filter(|o| !o.is_obstacle && o.category.info().implicit.contains(phrase))
                    .count()
                    == 1
            });
            if phrase.is_some() {
                options.push(3);
            }
            match options[rng.below(options.len())] {
                0 => {
                    let noun = pick(rng, info.synonyms);
                    fill(pick(rng, go), &format!("{} {noun}", object.colour.word()))
                }
                1 => {
                    let size = if object.scale > 1.08 {
                        "big "
                    } else if object.scale < 0.95 {
                        "small "
                    } else {
                        ""
                    };
                    let filler = pick(rng, &["", "nice ", "shiny ", "old ", "new "]);
                    fill(
                        pick(rng, go),
                        &format!(
                            "{filler}{size}{} {}",
                            object.finish.word(),
                            colour_noun(object, false)
                        ),
                    )
                }
                2 => {
                    let wrong: Vec<Colour> = Colour::ALL
                        .into_iter()
                        .filter(|c| *c != object.colour)
                        .collect();
                    let c = wrong[rng.below(wrong.len())];
                    fill(pick(rng, go), &format!("{} {}", c.word(), info.noun))
                }
                3 => fill(pick(rng, implicit), phrase.unwrap_or(info.noun)),
                _ => fill(pick(rng, long), &colour_noun(object, rng.uniform() < 0.5)),
            }
        }
        PromptKind::Multiple => {
            if peers.is_empty() {
                return None;
            }
            let description = relation(world, object, &peers, observer, rng)?;
            fill(pick(rng, go), &description)
        }
    };
    Some(Prompt { text, kind, target })
}

/// "chair next to the black suitcase", "nearest chair", "chair on the left".
fn relation(
    world: &World,
    object: &Object,
    peers: &[&Object],
    observer: &Pose2,
    rng: &mut SampleRng,
) -> Option<String> {
    let noun = object.category.info().noun;
    let mut options: Vec<String> = Vec::new();
    // Next to an anchor of another category that is nearer to the target than to any peer.
    let gap = |a: &Object, b: &Object| crate::world::polygon_gap(&a.footprint(), &b.footprint());
    let anchor = world
        .objects
        .iter()
        .filter(|o| o.category != object.category && !o.is_obstacle)
        .filter(|o| {
            // The anchor's own description must be unique.
            world
                .objects
                .iter()
                .filter(|p| p.category == o.category && p.colour == o.colour && !p.is_obstacle)
                .count()
                == 1
        })
        .map(|o| (gap(o, object), o))
        .filter(|(d, o)| *d < 1.5 && peers.iter().all(|p| gap(o, p) > d + 0.75))
        .min_by(|a, b| a.0.total_cmp(&b.0));
    if let Some((_, a)) = anchor {
        let word = ["next to", "beside", "near"][rng.below(3)];
        options.push(format!("{noun} {word} the {}", colour_noun(a, false)));
    }
    // Nearest to the robot, by a clear margin.
    let dist = |o: &Object| (o.centre_m() - observer.position()).norm();
    if peers.iter().all(|p| dist(p) > dist(object) + 0.75) {
        options.push(format!("{} {noun}", ["nearest", "closest"][rng.below(2)]));
    }
    // Leftmost or rightmost of those in front of the robot, by a clear angle.
    let bearing = |o: &Object| {
        let l = observer.to_local(o.centre_m());
        l.y.atan2(l.x)
    };
    let front: Vec<f32> = peers
        .iter()
        .map(|p| bearing(p))
        .filter(|b| b.abs() < 0.8)
        .collect();
    let b = bearing(object);
    if b.abs() < 0.6 && !front.is_empty() {
        if front.iter().all(|f| *f < b - 0.2) {
            options.push(format!("{noun} on the left"));
        } else if front.iter().all(|f| *f > b + 0.2) {
            options.push(format!("{noun} on the right"));
        }
    }
    if options.is_empty() {
        return None;
    }
    Some(options.swap_remove(rng.below(options.len())))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::catalog::Category;
    use crate::geometry::V2;
    use crate::world::SceneKind;

    #[test]
    fn a_colour_prompt_needs_a_colour_no_peer_shares() {
        let mut world = World::room(V2::new(-5.0, -4.0), V2::new(5.0, 4.0), Some(3.0));
        let first = world.add_object(Object::red_box(V2::new(2.0, 0.0), 0.5));
        let noun = Category::Box.info().noun;
        // Eval worlds (`room` is one) use the held-out templates.
        assert_eq!(
            colour_prompt(&world, first).as_deref(),
            Some(format!("go toward the red {noun}").as_str())
        );
        let second = world.add_object(Object::red_box(V2::new(-2.0, 0.0), 0.5));
        assert_eq!(colour_prompt(&world, first), None);
        assert_eq!(colour_prompt(&world, second), None);
        assert_eq!(colour_prompt(&world, 99), None, "no such object");
    }

    #[test]
    fn a_noun_prompt_names_the_kind_alone_whatever_its_peers() {
        let mut world = World::room(V2::new(-5.0, -4.0), V2::new(5.0, 4.0), Some(3.0));
        let first = world.add_object(Object::red_box(V2::new(2.0, 0.0), 0.5));
        let second = world.add_object(Object::red_box(V2::new(-2.0, 0.0), 0.5));
        let noun = Category::Box.info().noun;
        for target in [first, second] {
            assert_eq!(
                noun_prompt(&world, target).as_deref(),
                Some(format!("go toward the {noun}").as_str())
            );
        }
        assert_eq!(noun_prompt(&world, 99), None, "no such object");
    }

    #[test]
    fn template_sets_are_disjoint() {
        let (a, b, c) = templates(Split::Train);
        let (x, y, z) = templates(Split::Eval);
        for t in a.iter().chain(b).chain(c) {
            assert!(
                !x.contains(t) && !y.contains(t) && !z.contains(t),
                "{t} in both splits"
            );
        }
        // Training's rewordings and the labeling templates stay out of the evaluation's too.
        let data = lelan_data::label::instruct::TEMPLATES.iter();
        for t in lelan_data::batch::PARAPHRASES.iter().chain(data) {
            assert!(
                !x.contains(t) && !y.contains(t) && !z.contains(t),
                "{t} is an evaluation wording"
            );
        }
    }

    #[test]
    fn prompts_name_their_target_and_relations_need_peers() {
        let mut rng = SampleRng(3);
        let mut seen = [0usize; 3];
        for seed in 0..20 {
            let world = World::generate(seed, Split::Eval, SceneKind::Office);
            let observer = Pose2::new(0.0, 0.0, 0.0);
            for o in &world.objects {
                for (k, kind) in PromptKind::ALL.into_iter().enumerate() {
                    let Some(p) = generate(&world, o.instance, kind, &observer, &mut rng) else {
                        continue;
                    };
                    seen[k] += 1;
                    let noun = o.category.info().noun;
                    let peers = world
                        .objects
                        .iter()
                        .filter(|q| q.category == o.category)
                        .count();
                    match kind {
                        PromptKind::Simple => {
                            assert!(
                                p.text.contains(noun) && p.text.contains(o.colour.word()),
                                "{}",
                                p.text
                            )
                        }
                        PromptKind::Multiple => {
                            assert!(peers >= 2 && p.text.contains(noun), "{}", p.text)
                        }
                        PromptKind::Noisy => {
                            // Noisy, but about the target: its noun, a synonym, or an
                            // implicit description of its category.
                            let info = o.category.info();
                            let names = std::iter::once(&info.noun)
                                .chain(info.synonyms)
                                .chain(info.implicit)
                                .any(|n| p.text.contains(n));
                            assert!(names, "{} names no {noun}", p.text);
                        }
                    }
                }
            }
        }
        assert!(seen.iter().all(|&n| n > 10), "prompts per kind: {seen:?}");
    }
}

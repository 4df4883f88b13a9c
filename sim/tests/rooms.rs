//! Generated rooms as a whole: their present targets can be seen from some reachable state, and the
//! goal distances obey the shortest-path equations over the transition table.

use omt_common::objects::object_id;
use omt_sim::render::{RenderConfig, Renderer};
use omt_sim::scene::generate;
use omt_sim::table::StateTable;

#[test]
fn targets_are_visible_somewhere_and_distances_are_shortest() {
    let renderer = Renderer::new(RenderConfig::default()).expect("default config");
    for name in ["FloorPlan401", "FloorPlan305"] {
        let scene = generate(name, 0).expect("known room");
        let table = StateTable::build(&scene, &renderer, 2);
        assert_eq!(table.detections.len(), table.world.num_states());
        let absent = scene.absent_targets();
        for t in scene.room_type.targets() {
            if absent.contains(t) {
                continue;
            }
            let id = object_id(t).expect("vocabulary name");
            let d = table.goal_distances(id, 1.5);
            assert!(d.contains(&0), "{name}: {t} is present but never visible");
            for (s, ds) in d.iter().enumerate() {
                let best = table.world.transitions()[s]
                    .iter()
                    .filter(|n| **n >= 0)
                    .map(|n| d[*n as usize])
                    .filter(|v| *v >= 0)
                    .min();
                match *ds {
                    0 => assert!(table.goal_states(id, 1.5)[s]),
                    -1 => {
                        assert!(best.is_none(), "{name} {t}: state {s} unreachable but a successor reaches")
                    }
                    v => assert_eq!(Some(v - 1), best, "{name} {t}: state {s}"),
                }
            }
        }
    }
}

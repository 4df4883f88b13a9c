//! omt-sim: an indoor simulator with AI2-THOR's task semantics.
//!
//! Data flow: [`scene`] generates a room, [`world`] turns its walkable cells into agent states and
//! transitions, [`render`] draws a state's view and its boxes, [`task`] holds the episode rules
//! (reward, termination, the object context grid) over per-state data, and [`env`] puts them together
//! as `reset`/`step`. [`table`] computes the per-state data (boxes, goal distances) of a whole room,
//! which the dataset builder stores. [`builder`] renders and encodes every state of a room once into a
//! [`dataset`] file ([`dataset::RoomData`] is one room's file, [`dataset::Dataset`] the rooms a process
//! opens), and [`offline`] steps environments over those files by table lookup. [`scene::select_scenes`]
//! turns a `--scenes` value into room names. [`image`], [`map`] and [`stats`] serve people.
//!
//! [`relations::build_model`] is where every process builds its network (the learner, each actor and
//! evaluation): it builds the model of a `[model]` config and, for the scene-prior network,
//! the object-relation graph of the training rooms, so that all of them get the same network.

pub mod builder;
pub mod cli;
pub mod dataset;
pub mod encoder;
pub mod env;
pub mod image;
pub mod map;
pub mod offline;
pub mod relations;
pub mod render;
pub mod rng;
pub mod scene;
pub mod stats;
pub mod table;
pub mod task;
pub mod world;

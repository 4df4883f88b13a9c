//! The object vocabulary and the paper's targets.
//!
//! Ids are the indices of the reference `create_dataset.py` `OBJECT_IDS` (147 names, 0 = Undefined),
//! so that datasets made from real AI2-THOR and ours share one id space (`docs/paper.md` lists them).

use serde::{Deserialize, Serialize};

/// Number of object names (ids 0..147).
pub const NUM_OBJECTS: usize = 147;

/// Object names by id, exactly the reference order.
#[rustfmt::skip]
pub const OBJECT_NAMES: [&str; NUM_OBJECTS] = [
    "Undefined", "Apple", "AppleSliced", "Tomato", "TomatoSliced", "Bread", "BreadSliced", "Sink", "Pot",
    "Pan", "Knife", "Fork", "Spoon", "Bowl", "Toaster", "CoffeeMachine", "Microwave", "StoveBurner",
    "Fridge", "Cabinet", "Egg", "Chair", "Lettuce", "Potato", "Mug", "Plate", "TableTop", "CounterTop",
    "GarbageCan", "Omelette", "EggShell", "EggCracked", "StoveKnob", "Container", "Cup", "ButterKnife",
    "PotatoSliced", "MugFilled", "BowlFilled", "Statue", "LettuceSliced", "ContainerFull", "BowlDirty",
    "Sandwich", "Television", "HousePlant", "TissueBox", "VacuumCleaner", "Painting", "WateringCan",
    "Laptop", "RemoteControl", "Box", "Newspaper", "TissueBoxEmpty", "PaintingHanger", "KeyChain", "Dirt",
    "CellPhone", "CreditCard", "Cloth", "Candle", "Toilet", "Plunger", "Bathtub", "ToiletPaper",
    "ToiletPaperHanger", "SoapBottle", "SoapBottleFilled", "SoapBar", "ShowerDoor", "SprayBottle",
    "ScrubBrush", "ToiletPaperRoll", "Lamp", "LightSwitch", "Bed", "Book", "AlarmClock", "SportsEquipment",
    "Pen", "Pencil", "Blinds", "Mirror", "TowelHolder", "Towel", "Watch", "MiscTableObject", "ArmChair",
    "BaseballBat", "BasketBall", "Faucet", "Boots", "Glassbottle", "DishSponge", "Drawer", "FloorLamp",
    "Kettle", "LaundryHamper", "LaundryHamperLid", "Lighter", "Ottoman", "PaintingSmall", "PaintingMedium",
    "PaintingLarge", "PaintingHangerSmall", "PaintingHangerMedium", "PaintingHangerLarge", "PanLid",
    "PaperTowelRoll", "PepperShaker", "PotLid", "SaltShaker", "Safe", "SmallMirror", "Sofa",
    "SoapContainer", "Spatula", "TeddyBear", "TennisRacket", "Tissue", "Vase", "WallMirror",
    "MassObjectSpawner", "MassScale", "Footstool", "Shelf", "Dresser", "Desk", "NightStand", "Pillow",
    "Bench", "Cart", "ShowerGlass", "DeskLamp", "Window", "BathtubBasin", "SinkBasin", "CD", "Curtains",
    "Poster", "HandTowel", "HandTowelHolder", "Ladle", "WineBottle", "ShowerCurtain", "ShowerHead",
];

/// An object id (index into [`OBJECT_NAMES`]).
pub type ObjectId = u16;

/// The id of `name`, or `None` for a name outside the vocabulary.
pub fn object_id(name: &str) -> Option<ObjectId> {
    OBJECT_NAMES.iter().position(|n| *n == name).map(|i| i as ObjectId)
}

/// The four iTHOR room types.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum RoomType {
    Kitchen,
    LivingRoom,
    Bedroom,
    Bathroom,
}

impl RoomType {
    /// All room types, in iTHOR's numbering order.
    pub const ALL: [RoomType; 4] =
        [RoomType::Kitchen, RoomType::LivingRoom, RoomType::Bedroom, RoomType::Bathroom];

    /// The room type of a scene number (1-30 kitchen, 201-230 living room, 301-330 bedroom, 401-430
    /// bathroom), or `None` for any other number.
    pub fn of_scene_number(n: u32) -> Option<RoomType> {
        match n {
            1..=30 => Some(RoomType::Kitchen),
            201..=230 => Some(RoomType::LivingRoom),
            301..=330 => Some(RoomType::Bedroom),
            401..=430 => Some(RoomType::Bathroom),
            _ => None,
        }
    }

    /// The first scene number of this type (1, 201, 301, 401).
    pub fn first_scene_number(self) -> u32 {
        match self {
            RoomType::Kitchen => 1,
            RoomType::LivingRoom => 201,
            RoomType::Bedroom => 301,
            RoomType::Bathroom => 401,
        }
    }

    /// The paper's target objects for this room type (Sec. IV-A).
    pub fn targets(self) -> &'static [&'static str] {
        match self {
            RoomType::Kitchen => &["Toaster", "Microwave", "Fridge", "CoffeeMachine", "GarbageCan", "Bowl"],
            RoomType::LivingRoom => &["Pillow", "Laptop", "Television", "GarbageCan", "Bowl"],
            RoomType::Bedroom => &["HousePlant", "Lamp", "Book", "AlarmClock"],
            RoomType::Bathroom => &["Sink", "ToiletPaper", "SoapBottle", "LightSwitch"],
        }
    }

    /// A short lowercase name ("kitchen", "living_room", "bedroom", "bathroom").
    pub fn name(self) -> &'static str {
        match self {
            RoomType::Kitchen => "kitchen",
            RoomType::LivingRoom => "living_room",
            RoomType::Bedroom => "bedroom",
            RoomType::Bathroom => "bathroom",
        }
    }
}

/// Which split a scene belongs to under the reference split: 1-20 of each type train, 22-26
/// evaluation, the rest (21, 27-30) validation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Split {
    Train,
    Val,
    Eval,
}

/// The split of scene number `n`, or `None` when `n` names no iTHOR room.
pub fn split_of(n: u32) -> Option<Split> {
    let ty = RoomType::of_scene_number(n)?;
    match n - ty.first_scene_number() + 1 {
        1..=20 => Some(Split::Train),
        22..=26 => Some(Split::Eval),
        _ => Some(Split::Val),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vocabulary_matches_reference_ids() {
        assert_eq!(object_id("Undefined"), Some(0));
        assert_eq!(object_id("Sink"), Some(7));
        assert_eq!(object_id("Toaster"), Some(14));
        assert_eq!(object_id("Pillow"), Some(130));
        assert_eq!(object_id("ShowerHead"), Some(146));
        assert_eq!(object_id("Spaceship"), None);
        for ty in RoomType::ALL {
            for t in ty.targets() {
                assert!(object_id(t).is_some(), "target {t} not in the vocabulary");
            }
        }
    }

    #[test]
    fn split_is_the_reference_split() {
        assert_eq!(split_of(1), Some(Split::Train));
        assert_eq!(split_of(220), Some(Split::Train));
        assert_eq!(split_of(321), Some(Split::Val));
        assert_eq!(split_of(422), Some(Split::Eval));
        assert_eq!(split_of(426), Some(Split::Eval));
        assert_eq!(split_of(427), Some(Split::Val));
        assert_eq!(split_of(31), None);
        assert_eq!(RoomType::of_scene_number(215), Some(RoomType::LivingRoom));
    }
}

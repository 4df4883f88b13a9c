//! What each object class looks like: its colour, its material and, for small objects, its size.
//!
//! Colours are per class so that a detector (or a person) can tell classes apart, and the generator
//! varies them per instance. Sizes are rough real-world sizes in metres, so that the 1.5 m
//! visibility rule and box areas behave as in AI2-THOR.

use omt_common::objects::{ObjectId, OBJECT_NAMES};

/// A procedural texture, evaluated by the renderer from the world position of a pixel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Material {
    /// Flat paint with a faint roughness.
    Paint,
    /// Wood grain: stripes with noise.
    Wood,
    /// Fabric weave.
    Fabric,
    /// Brushed metal: vertical gradient.
    Metal,
    /// Flat plastic.
    Plastic,
    /// Glossy white-ish ceramic.
    Ceramic,
    /// A dark screen with a faint reflection.
    Screen,
    /// Glass: light bluish, with a frame line.
    Glass,
    /// Large floor tiles with grout lines.
    Tile,
    /// Small wall/floor tiles (bathrooms).
    SmallTile,
    /// Carpet speckle.
    Carpet,
    /// Plant leaves.
    Leaf,
    /// Paper/print with lines.
    Paper,
    /// Stone counter top speckle.
    Stone,
}

/// Colour and material of a class.
pub fn style_of(class: ObjectId) -> ([f32; 3], Material) {
    use Material::*;
    let name = OBJECT_NAMES.get(class as usize).copied().unwrap_or("Undefined");
    let (c, m): ([u8; 3], Material) = match name {
        "Apple" | "AppleSliced" => ([200, 30, 35], Plastic),
        "Tomato" | "TomatoSliced" => ([230, 50, 30], Plastic),
        "Bread" | "BreadSliced" => ([200, 150, 80], Fabric),
        "Sink" | "SinkBasin" | "BathtubBasin" => ([225, 228, 232], Ceramic),
        "Pot" | "PotLid" => ([90, 90, 95], Metal),
        "Pan" | "PanLid" => ([40, 40, 45], Metal),
        "Knife" | "ButterKnife" | "Fork" | "Spoon" | "Ladle" | "Spatula" => ([190, 190, 200], Metal),
        "Bowl" | "BowlFilled" | "BowlDirty" => ([60, 120, 200], Ceramic),
        "Toaster" => ([200, 60, 50], Metal),
        "CoffeeMachine" => ([35, 35, 38], Plastic),
        "Microwave" => ([210, 210, 215], Metal),
        "StoveBurner" => ([25, 25, 25], Metal),
        "StoveKnob" => ([120, 120, 120], Plastic),
        "Fridge" => ([232, 232, 236], Metal),
        "Cabinet" | "Drawer" => ([150, 110, 70], Wood),
        "Egg" | "EggShell" | "EggCracked" | "Omelette" => ([240, 225, 190], Ceramic),
        "Chair" => ([120, 80, 45], Wood),
        "Lettuce" | "LettuceSliced" => ([90, 180, 60], Leaf),
        "Potato" | "PotatoSliced" => ([170, 130, 80], Fabric),
        "Mug" | "MugFilled" => ([240, 170, 40], Ceramic),
        "Plate" => ([245, 245, 240], Ceramic),
        "TableTop" => ([140, 95, 55], Wood),
        "CounterTop" => ([170, 165, 160], Stone),
        "GarbageCan" => ([70, 110, 80], Plastic),
        "Container" | "ContainerFull" => ([180, 200, 220], Plastic),
        "Cup" => ([120, 200, 220], Glass),
        "Statue" => ([180, 170, 150], Stone),
        "Sandwich" => ([210, 170, 110], Fabric),
        "Television" => ([20, 20, 24], Screen),
        "HousePlant" => ([40, 140, 50], Leaf),
        "TissueBox" | "TissueBoxEmpty" | "Tissue" => ([120, 170, 220], Paper),
        "VacuumCleaner" => ([180, 40, 120], Plastic),
        "Painting" | "PaintingSmall" | "PaintingMedium" | "PaintingLarge" | "Poster" => {
            ([180, 120, 60], Paper)
        }
        "PaintingHanger" | "PaintingHangerSmall" | "PaintingHangerMedium" | "PaintingHangerLarge" => {
            ([100, 100, 100], Metal)
        }
        "WateringCan" => ([60, 160, 90], Metal),
        "Laptop" => ([55, 55, 62], Screen),
        "RemoteControl" => ([30, 30, 30], Plastic),
        "Box" => ([190, 150, 100], Paper),
        "Newspaper" => ([215, 215, 205], Paper),
        "KeyChain" => ([210, 180, 40], Metal),
        "Dirt" => ([100, 80, 60], Carpet),
        "CellPhone" => ([25, 25, 30], Screen),
        "CreditCard" => ([40, 90, 170], Plastic),
        "Cloth" | "Towel" | "HandTowel" => ([120, 180, 200], Fabric),
        "Candle" => ([245, 235, 200], Plastic),
        "Toilet" => ([235, 235, 238], Ceramic),
        "Plunger" => ([160, 30, 30], Plastic),
        "Bathtub" => ([230, 230, 232], Ceramic),
        "ToiletPaper" | "ToiletPaperRoll" | "PaperTowelRoll" => ([250, 250, 245], Paper),
        "ToiletPaperHanger" | "TowelHolder" | "HandTowelHolder" => ([170, 170, 178], Metal),
        "SoapBottle" | "SoapBottleFilled" => ([230, 90, 160], Plastic),
        "SoapBar" => ([240, 200, 220], Plastic),
        "ShowerDoor" | "ShowerGlass" => ([190, 220, 230], Glass),
        "SprayBottle" => ([40, 170, 200], Plastic),
        "ScrubBrush" => ([230, 190, 30], Plastic),
        "Lamp" => ([250, 220, 150], Fabric),
        "DeskLamp" => ([40, 40, 45], Metal),
        "FloorLamp" => ([240, 230, 200], Fabric),
        "LightSwitch" => ([245, 245, 240], Plastic),
        "Bed" => ([235, 235, 245], Fabric),
        "Book" => ([160, 40, 50], Paper),
        "AlarmClock" => ([220, 50, 50], Plastic),
        "SportsEquipment" | "BasketBall" => ([220, 110, 30], Fabric),
        "BaseballBat" => ([200, 170, 120], Wood),
        "TennisRacket" => ([60, 180, 60], Plastic),
        "Pen" | "Pencil" => ([40, 60, 160], Plastic),
        "Blinds" => ([235, 230, 215], Plastic),
        "Curtains" | "ShowerCurtain" => ([150, 60, 70], Fabric),
        "Mirror" | "SmallMirror" | "WallMirror" => ([200, 215, 225], Glass),
        "Watch" => ([120, 100, 60], Metal),
        "ArmChair" => ([150, 60, 50], Fabric),
        "Sofa" => ([70, 90, 140], Fabric),
        "Ottoman" | "Footstool" => ([130, 100, 140], Fabric),
        "Boots" => ([80, 50, 30], Fabric),
        "Faucet" | "ShowerHead" => ([200, 200, 210], Metal),
        "Glassbottle" | "WineBottle" => ([40, 110, 60], Glass),
        "DishSponge" => ([240, 220, 60], Fabric),
        "Kettle" => ([170, 170, 180], Metal),
        "LaundryHamper" | "LaundryHamperLid" => ([200, 180, 140], Fabric),
        "Lighter" => ([200, 40, 40], Plastic),
        "PepperShaker" => ([50, 50, 50], Ceramic),
        "SaltShaker" => ([245, 245, 245], Ceramic),
        "Safe" => ([60, 60, 70], Metal),
        "SoapContainer" => ([200, 220, 200], Ceramic),
        "TeddyBear" => ([160, 110, 60], Fabric),
        "Vase" => ([80, 60, 160], Ceramic),
        "Shelf" => ([110, 75, 45], Wood),
        "Dresser" => ([160, 120, 80], Wood),
        "Desk" => ([185, 150, 105], Wood),
        "NightStand" => ([120, 85, 55], Wood),
        "Pillow" => ([230, 200, 120], Fabric),
        "Bench" => ([140, 110, 70], Wood),
        "Cart" => ([150, 150, 160], Metal),
        "Window" => ([170, 210, 240], Glass),
        "CD" => ([200, 200, 220], Plastic),
        "MiscTableObject" | "MassObjectSpawner" | "MassScale" => ([150, 150, 150], Plastic),
        _ => ([128, 128, 128], Plastic),
    };
    ([c[0] as f32 / 255.0, c[1] as f32 / 255.0, c[2] as f32 / 255.0], m)
}

/// Width (x), depth (z) and height of a small object that sits on a surface or the floor; `None` for
/// furniture and fixtures, which the generator builds from several boxes.
pub(crate) fn small_size(name: &str) -> Option<[f32; 3]> {
    Some(match name {
        "Apple" | "Tomato" | "Potato" | "Egg" => [0.08, 0.08, 0.08],
        "Bread" => [0.25, 0.12, 0.12],
        "Lettuce" => [0.16, 0.16, 0.14],
        "Pot" => [0.28, 0.28, 0.16],
        "Pan" => [0.3, 0.3, 0.05],
        "Knife" | "ButterKnife" | "Spatula" | "Ladle" => [0.25, 0.03, 0.02],
        "Fork" | "Spoon" => [0.18, 0.03, 0.02],
        "Bowl" => [0.18, 0.18, 0.08],
        "Toaster" => [0.26, 0.16, 0.2],
        "CoffeeMachine" => [0.22, 0.26, 0.36],
        "Microwave" => [0.44, 0.34, 0.28],
        "Mug" | "Cup" => [0.09, 0.09, 0.1],
        "Plate" => [0.24, 0.24, 0.02],
        "GarbageCan" => [0.32, 0.32, 0.5],
        "Kettle" => [0.2, 0.16, 0.24],
        "PaperTowelRoll" => [0.12, 0.12, 0.26],
        "PepperShaker" | "SaltShaker" => [0.05, 0.05, 0.1],
        "WineBottle" | "Glassbottle" => [0.08, 0.08, 0.3],
        "DishSponge" | "SoapBar" => [0.1, 0.07, 0.04],
        "SoapBottle" => [0.08, 0.08, 0.2],
        "SprayBottle" => [0.09, 0.09, 0.25],
        "Vase" => [0.14, 0.14, 0.3],
        "Statue" => [0.12, 0.12, 0.3],
        "HousePlant" => [0.35, 0.35, 0.6],
        "TissueBox" => [0.22, 0.12, 0.1],
        "Laptop" => [0.34, 0.24, 0.22],
        "RemoteControl" => [0.18, 0.05, 0.03],
        "Box" => [0.35, 0.3, 0.25],
        "Newspaper" => [0.3, 0.22, 0.02],
        "KeyChain" => [0.06, 0.04, 0.02],
        "CellPhone" => [0.15, 0.07, 0.01],
        "CreditCard" => [0.09, 0.055, 0.005],
        "Candle" => [0.07, 0.07, 0.12],
        "Book" => [0.22, 0.16, 0.04],
        "AlarmClock" => [0.14, 0.08, 0.12],
        "Pen" | "Pencil" => [0.15, 0.015, 0.015],
        "CD" => [0.13, 0.13, 0.01],
        "Watch" => [0.05, 0.05, 0.02],
        "TeddyBear" => [0.3, 0.22, 0.35],
        "BasketBall" => [0.24, 0.24, 0.24],
        "BaseballBat" => [0.8, 0.07, 0.07],
        "TennisRacket" => [0.65, 0.25, 0.04],
        "Boots" => [0.3, 0.25, 0.3],
        "WateringCan" => [0.3, 0.15, 0.25],
        "LaundryHamper" => [0.45, 0.45, 0.6],
        "Plunger" => [0.14, 0.14, 0.45],
        "ScrubBrush" => [0.12, 0.12, 0.4],
        "Cloth" => [0.25, 0.2, 0.02],
        "ToiletPaperRoll" => [0.11, 0.11, 0.11],
        "Lighter" => [0.03, 0.02, 0.08],
        "VacuumCleaner" => [0.35, 0.3, 0.9],
        "Safe" => [0.45, 0.4, 0.45],
        "Pillow" => [0.5, 0.2, 0.35],
        "Lamp" => [0.25, 0.25, 0.5],
        "DeskLamp" => [0.18, 0.18, 0.42],
        "Container" => [0.15, 0.15, 0.12],
        "SoapContainer" => [0.1, 0.1, 0.08],
        "MiscTableObject" => [0.1, 0.1, 0.1],
        _ => return None,
    })
}

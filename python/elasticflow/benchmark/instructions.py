"""Natural-language instructions for the 50 Meta-World v3 tasks (MT50).

The phrasings below were written for this project; they are not taken from Meta-World or from any
other benchmark.  Each task has two disjoint sets of phrasings:

``train``
    Four phrasings per task.  These are the only instructions used to build demonstrations, so
    they are the only words the policy ever sees during training.
``paraphrase``
    Two phrasings per task that never appear in training data.  They say the same thing with
    clearly different wording (other verbs, nouns and sentence structure) and are used to test
    whether the policy generalises to unseen language.

The policy receives no task id: tasks are told apart only by these words.  Every phrasing must
therefore identify its task uniquely, including its variant (a wall obstacle, pressing top-down,
acting from the side, moving something backwards toward the robot, and so on).  Phrasings for a
task without a variant deliberately carry the contrasting cue where one exists (for example
"from the front" for ``button-press-v3`` and "forward" for ``plate-slide-v3``).

All phrasings are imperative, start in lower case and carry no trailing period.
"""

from __future__ import annotations

__all__ = ["PARAPHRASE", "SPLITS", "TRAIN", "canonical", "instructions"]

SPLITS: tuple[str, ...] = ("train", "paraphrase")

TRAIN: dict[str, tuple[str, ...]] = {
    "assembly-v3": (
        "put the ring on the peg",
        "pick up the ring and slide it down onto the peg",
        "place the round nut over the peg",
        "assemble the ring onto the peg",
    ),
    "basketball-v3": (
        "dunk the basketball into the hoop",
        "pick up the ball and drop it through the basketball hoop",
        "grab the basketball and put it in the hoop",
        "score a basket with the ball",
    ),
    "bin-picking-v3": (
        "move the cube from one bin to the other bin",
        "pick the block out of its bin and drop it into the other bin",
        "transfer the cube into the neighbouring bin",
        "lift the block from the first bin and place it in the second bin",
    ),
    "box-close-v3": (
        "put the lid on the box",
        "close the box with its lid",
        "pick up the lid and place it on top of the box",
        "cover the box with the lid",
    ),
    "button-press-topdown-v3": (
        "press the button down from above",
        "push the button downward from the top",
        "press the top-down button",
        "press down vertically on the button",
    ),
    "button-press-topdown-wall-v3": (
        "press the button down from above next to the wall",
        "push the button downward from the top beside the wall",
        "press the top-down button behind the wall",
        "press down vertically on the button past the wall",
    ),
    "button-press-v3": (
        "press the button from the front",
        "push the button forward",
        "press the front-facing button in",
        "push the button in horizontally",
    ),
    "button-press-wall-v3": (
        "press the button from the front behind the wall",
        "push the button forward past the wall",
        "press the front-facing button behind the wall",
        "push the button in horizontally around the wall",
    ),
    "coffee-button-v3": (
        "press the button on the coffee machine",
        "push the coffee machine button",
        "press the coffee maker's button",
        "start the coffee machine by pressing its button",
    ),
    "coffee-pull-v3": (
        "pull the mug away from the coffee machine",
        "slide the cup out from under the coffee machine",
        "pull the coffee mug back toward the robot",
        "drag the mug away from the coffee maker",
    ),
    "coffee-push-v3": (
        "push the mug under the coffee machine",
        "slide the cup beneath the coffee machine spout",
        "push the coffee mug forward into the coffee maker",
        "move the mug under the coffee machine",
    ),
    "dial-turn-v3": (
        "turn the dial",
        "rotate the dial",
        "twist the dial around",
        "spin the dial to the goal",
    ),
    "disassemble-v3": (
        "take the ring off the peg",
        "lift the ring off the peg",
        "remove the round nut from the peg",
        "pull the ring up and off the peg",
    ),
    "door-close-v3": (
        "close the door",
        "push the door shut",
        "swing the door closed",
        "shut the door",
    ),
    "door-lock-v3": (
        "lock the door",
        "turn the door lock down",
        "rotate the lock on the door to lock it",
        "lock the door by turning its knob",
    ),
    "door-open-v3": (
        "open the door",
        "pull the door open",
        "swing the door open",
        "open the door by its handle",
    ),
    "door-unlock-v3": (
        "unlock the door",
        "turn the door lock to the unlocked position",
        "rotate the lock on the door to unlock it",
        "unlock the door by turning its knob",
    ),
    "drawer-close-v3": (
        "close the drawer",
        "push the drawer shut",
        "push the drawer in",
        "slide the drawer closed",
    ),
    "drawer-open-v3": (
        "open the drawer",
        "pull the drawer open",
        "pull the drawer out",
        "slide the drawer open by its handle",
    ),
    "faucet-close-v3": (
        "close the faucet",
        "turn the faucet off",
        "rotate the faucet handle to the closed position",
        "swing the faucet handle closed",
    ),
    "faucet-open-v3": (
        "open the faucet",
        "turn the faucet on",
        "rotate the faucet handle to the open position",
        "swing the faucet handle open",
    ),
    "hammer-v3": (
        "hammer the nail into the wall",
        "pick up the hammer and hit the nail",
        "use the hammer to drive in the nail",
        "grab the hammer and pound the nail in",
    ),
    "hand-insert-v3": (
        "insert the block down into the hole",
        "pick up the cube and drop it into the hole",
        "lower the block into the hole in the table",
        "place the cube down inside the hole",
    ),
    "handle-press-side-v3": (
        "press the handle down from the side",
        "push the sideways handle downward",
        "press down on the handle at the side",
        "push the side handle down",
    ),
    "handle-press-v3": (
        "press the handle down",
        "push the handle downward from the front",
        "press down on the handle in front of you",
        "push the front handle down",
    ),
    "handle-pull-side-v3": (
        "pull the handle up from the side",
        "lift the sideways handle upward",
        "pull up on the handle at the side",
        "raise the side handle",
    ),
    "handle-pull-v3": (
        "pull the handle up",
        "lift the handle upward from the front",
        "pull up on the handle in front of you",
        "raise the front handle",
    ),
    "lever-pull-v3": (
        "pull the lever up",
        "raise the lever",
        "lift the lever upward",
        "pull up on the lever",
    ),
    "peg-insert-side-v3": (
        "insert the peg into the hole from the side",
        "push the peg sideways into the hole",
        "slide the peg into the side hole",
        "pick up the peg and insert it sideways",
    ),
    "peg-unplug-side-v3": (
        "unplug the peg from the side",
        "pull the peg out sideways",
        "pull the plug out of the hole sideways",
        "remove the peg from the hole at the side",
    ),
    "pick-out-of-hole-v3": (
        "pick the puck out of the hole",
        "lift the puck out of the hole and raise it to the goal",
        "take the puck out of the hole",
        "remove the puck from the hole",
    ),
    "pick-place-v3": (
        "pick up the puck and place it at the goal",
        "grasp the puck and move it to the target",
        "lift the puck and put it at the goal position",
        "pick and place the puck at the target",
    ),
    "pick-place-wall-v3": (
        "pick up the puck and place it at the goal behind the wall",
        "lift the puck over the wall and put it at the target",
        "grasp the puck and carry it over the wall to the goal",
        "pick and place the puck past the wall",
    ),
    "plate-slide-back-side-v3": (
        "slide the plate sideways back out of the goal",
        "pull the plate out of the side net",
        "slide the plate back sideways out of the goal",
        "move the plate sideways out of the net to the center",
    ),
    "plate-slide-back-v3": (
        "slide the plate back out of the goal",
        "pull the plate backward out of the net",
        "slide the plate back toward you",
        "pull the plate out of the goal toward the robot",
    ),
    "plate-slide-side-v3": (
        "slide the plate sideways into the goal",
        "push the plate to the side into the net",
        "move the plate sideways into the side goal",
        "push the plate sideways into the net",
    ),
    "plate-slide-v3": (
        "slide the plate forward into the goal",
        "push the plate forward into the net",
        "slide the plate away from you into the goal",
        "push the plate straight ahead into the net",
    ),
    "push-back-v3": (
        "push the block back toward the robot",
        "slide the block backward to the goal",
        "pull the block back to the target",
        "bring the block backward to the goal near the robot",
    ),
    "push-v3": (
        "push the puck to the goal",
        "slide the puck forward to the target",
        "push the puck across the table to the goal",
        "nudge the puck to the target position",
    ),
    "push-wall-v3": (
        "push the puck around the wall to the goal",
        "slide the puck past the wall to the target",
        "push the puck to the goal behind the wall",
        "nudge the puck around the wall to the target position",
    ),
    "reach-v3": (
        "reach to the goal position",
        "move the gripper to the target point",
        "move your hand to the goal",
        "reach the target location",
    ),
    "reach-wall-v3": (
        "reach over the wall to the goal position",
        "move the gripper past the wall to the target point",
        "reach the goal behind the wall",
        "move your hand around the wall to the target",
    ),
    "shelf-place-v3": (
        "pick up the block and place it on the shelf",
        "put the cube onto the shelf",
        "lift the block and set it on the shelf",
        "place the cube on the shelf",
    ),
    "soccer-v3": (
        "kick the ball into the goal",
        "push the soccer ball into the net",
        "score a goal with the soccer ball",
        "roll the ball into the soccer goal",
    ),
    "stick-pull-v3": (
        "use the stick to pull the thermos to the goal",
        "grab the stick and pull the container with it",
        "pull the thermos with the stick",
        "hook the thermos with the stick and drag it to the target",
    ),
    "stick-push-v3": (
        "use the stick to push the thermos to the goal",
        "grab the stick and push the container with it",
        "push the thermos with the stick",
        "hold the stick and push the thermos to the target with it",
    ),
    "sweep-into-v3": (
        "sweep the cube into the hole",
        "push the block across the table into the hole",
        "sweep the block along the table into the hole",
        "slide the cube over the table into the hole",
    ),
    "sweep-v3": (
        "sweep the cube off the table",
        "push the block off the edge of the table",
        "sweep the block to the table edge and off",
        "slide the cube off the side of the table",
    ),
    "window-close-v3": (
        "close the window",
        "slide the window shut",
        "push the window closed sideways",
        "shut the sliding window",
    ),
    "window-open-v3": (
        "open the window",
        "slide the window open",
        "push the window open sideways",
        "open the sliding window",
    ),
}

PARAPHRASE: dict[str, tuple[str, ...]] = {
    "assembly-v3": (
        "grab the washer and fit it over the upright post",
        "lower the hoop around the standing pole",
    ),
    "basketball-v3": (
        "grasp the orange sphere and sink it through the net on the backboard",
        "carry the sphere up high and release it over the rim",
    ),
    "bin-picking-v3": (
        "carry the little cube over into the empty container",
        "shift the object across so it rests in the second container",
    ),
    "box-close-v3": (
        "grab the cap by its knob and seat it on the crate",
        "shut the crate by setting its top in place",
    ),
    "button-press-topdown-v3": (
        "poke the switch, coming at it from overhead",
        "lower the fingertips onto the upward-facing switch until it clicks",
    ),
    "button-press-topdown-wall-v3": (
        "poke the switch from overhead while avoiding the brick barrier",
        "lower the fingertips onto the upward-facing switch beyond the obstacle",
    ),
    "button-press-v3": (
        "poke the switch straight ahead with the gripper",
        "drive the fingertips forward into the switch mounted facing you",
    ),
    "button-press-wall-v3": (
        "poke the switch straight ahead, steering clear of the brick barrier",
        "drive the fingertips forward into the switch hidden beyond the obstacle",
    ),
    "coffee-button-v3": (
        "hit the switch on the espresso maker",
        "poke the brew switch of the espresso appliance",
    ),
    "coffee-pull-v3": (
        "retrieve the drinking vessel from beneath the espresso spout",
        "bring the beverage container back toward you, off the brewer",
    ),
    "coffee-push-v3": (
        "shove the drinking vessel in below the espresso nozzle",
        "guide the beverage container forward until it rests beneath the brewer",
    ),
    "dial-turn-v3": (
        "crank the round knob a half rotation",
        "swivel the circular control knob",
    ),
    "disassemble-v3": (
        "grab the washer and raise it clear of the upright post",
        "free the hoop from the standing pole by hoisting it",
    ),
    "door-close-v3": (
        "press the hinged panel back until it meets its frame",
        "return the open entryway panel to its latched position",
    ),
    "door-lock-v3": (
        "secure the entryway by flipping its latch lever downward",
        "twist the bolt on the hinged panel into the fastened position",
    ),
    "door-open-v3": (
        "haul the hinged panel toward you so it stands ajar",
        "draw the entryway panel wide on its hinges",
    ),
    "door-unlock-v3": (
        "free the entryway by flipping its latch lever back",
        "twist the bolt on the hinged panel into the released position",
    ),
    "drawer-close-v3": (
        "shove the sliding compartment back into the cabinet",
        "retract the cabinet tray until it is flush",
    ),
    "drawer-open-v3": (
        "draw the sliding compartment outward toward you",
        "extend the cabinet tray by tugging on its grip",
    ),
    "faucet-close-v3": (
        "stop the water at the tap",
        "cut the flow by swiveling the spigot lever back",
    ),
    "faucet-open-v3": (
        "get the water running at the tap",
        "start the flow by swiveling the spigot lever",
    ),
    "hammer-v3": (
        "swing the mallet to sink the spike",
        "knock the metal pin flush using a mallet",
    ),
    "hand-insert-v3": (
        "grasp the small square piece and sink it down through the opening",
        "deposit the item in the cavity in the tabletop",
    ),
    "handle-press-side-v3": (
        "force the laterally mounted grip bar to its lowest point",
        "bear down on the crank arm that sticks out to one flank",
    ),
    "handle-press-v3": (
        "force the grip bar facing you to its lowest point",
        "bear down on the crank arm until it bottoms out",
    ),
    "handle-pull-side-v3": (
        "haul the laterally mounted grip bar to its highest point",
        "yank the crank arm on one flank skyward",
    ),
    "handle-pull-v3": (
        "haul the grip bar facing you to its highest point",
        "yank the crank arm skyward until it tops out",
    ),
    "lever-pull-v3": (
        "rotate the control stick until it stands vertical",
        "flip the pivoting bar upright",
    ),
    "peg-insert-side-v3": (
        "grab the rod and feed it horizontally into the box's opening",
        "plug the cylindrical pin laterally into the socket",
    ),
    "peg-unplug-side-v3": (
        "extract the rod horizontally from its socket",
        "yank the cylindrical pin laterally free of the block",
    ),
    "pick-out-of-hole-v3": (
        "retrieve the disc from the cavity and hold it up in the air",
        "extract the round piece from the pit and hoist it to the marker",
    ),
    "pick-place-v3": (
        "grab the round token, raise it into the air and set it at the marker",
        "carry the small cylinder through the air to the marked spot",
    ),
    "pick-place-wall-v3": (
        "grab the round token and hoist it across the brick barrier to the marker",
        "carry the small cylinder through the air, clearing the obstacle, to the marked spot",
    ),
    "plate-slide-back-side-v3": (
        "draw the dish crosswise out of the cage",
        "retrieve the flat dish from the receptacle on one flank, gliding it to the middle",
    ),
    "plate-slide-back-v3": (
        "draw the dish from the cage back to the arm",
        "retrieve the flat dish, gliding it rearward from the receptacle",
    ),
    "plate-slide-side-v3": (
        "shove the dish over to one flank until it lands in the cage",
        "glide the flat dish crosswise into the receptacle",
    ),
    "plate-slide-v3": (
        "shove the dish ahead until it lands in the cage",
        "glide the flat dish outward, away from the arm, into the receptacle",
    ),
    "push-back-v3": (
        "draw the square piece in toward the arm's base until it sits on the marker",
        "drag the little box closer to yourself onto the marked spot",
    ),
    "push-v3": (
        "shove the small cylinder ahead until it sits on the marker",
        "move the round token forward along the tabletop onto the marked spot",
    ),
    "push-wall-v3": (
        "shove the small cylinder ahead, steering it past the brick barrier onto the marker",
        "move the round token along the tabletop, avoiding the obstacle, to the marked spot",
    ),
    "reach-v3": (
        "bring the end effector over to the marked spot",
        "extend the arm until the fingertips arrive at the marker",
    ),
    "reach-wall-v3": (
        "bring the end effector across the brick barrier to the marked spot",
        "extend the arm beyond the obstacle so the fingertips arrive at the marker",
    ),
    "shelf-place-v3": (
        "grab the square piece and rest it on the rack",
        "stow the item up on the ledge of the bookcase",
    ),
    "soccer-v3": (
        "dribble the football until it is inside the netting",
        "tap the football forward so it rolls between the posts",
    ),
    "stick-pull-v3": (
        "wield the pole as a tool to haul the flask toward the marker",
        "grasp the long pole, hook the bottle, and draw it in",
    ),
    "stick-push-v3": (
        "wield the pole as a tool to shove the flask toward the marker",
        "grasp the long pole and press the bottle along the table with it",
    ),
    "sweep-into-v3": (
        "brush the small square piece along the surface until it drops through the opening",
        "nudge the item over the tabletop and into the cavity",
    ),
    "sweep-v3": (
        "brush the small square piece over the border of the tabletop",
        "knock the item sideways until it falls from the surface",
    ),
    "window-close-v3": (
        "glide the glass panel back across to seal the opening",
        "return the sash along its track until the gap disappears",
    ),
    "window-open-v3": (
        "glide the glass panel aside to let air in",
        "part the sash by shifting it along its track",
    ),
}

_BY_SPLIT: dict[str, dict[str, tuple[str, ...]]] = {"train": TRAIN, "paraphrase": PARAPHRASE}


def instructions(task: str, split: str = "train") -> tuple[str, ...]:
    """Return the phrasings of ``task`` (a Meta-World v3 name such as ``"reach-v3"``) in ``split``.

    Raises ``ValueError`` naming the offending argument when the task or split is unknown.
    """
    if split not in _BY_SPLIT:
        raise ValueError(f"split: unknown instruction split {split!r}; valid: {', '.join(SPLITS)}")
    table = _BY_SPLIT[split]
    if task not in table:
        raise ValueError(
            f"task: unknown Meta-World task {task!r}; valid: {', '.join(sorted(table))}"
        )
    return table[task]


def canonical(task: str) -> str:
    """Return the canonical (first ``train``) phrasing of ``task``."""
    return instructions(task, "train")[0]

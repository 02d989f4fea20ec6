"""The 31-part template's named parts: which limb role each part plays and which parts' joint points are limb joints.

The shipped models' part tree (``HMCConfig.part_parents``, 31 tree parts plus free ones) is the
template body's: part j is the template rig's joint j.  Real rigs name other joints, but every
humanoid rig has the same nine **roles** (:data:`ROLES`): the eight limb bones and the torso (hands
and feet go with their forearm and shin).  Training on real characters
(:mod:`hmc_usd.training.real_parts`) reads the template through these tables.
"""

from __future__ import annotations

#: The eight limb bones (the order of :data:`hmc_usd.eval.limbs.BONES`), the torso, then the hands, the
#: feet and the head (neck and head) split off the forearms, the shins and the torso.
ROLES = ("upper_arm_l", "forearm_l", "upper_arm_r", "forearm_r", "thigh_l", "shin_l", "thigh_r", "shin_r", "torso",
         "hand_l", "hand_r", "foot_l", "foot_r", "head")
TORSO = ROLES.index("torso")
#: Where each split role came from (the coarse nine-role reading of a rig: RigMap.roles).
SPLIT_FROM = {"hand_l": "forearm_l", "hand_r": "forearm_r", "foot_l": "shin_l", "foot_r": "shin_r", "head": "torso"}

#: Role (index into :data:`ROLES`) of each of the template's 31 tree parts.
PART_ROLE = (
    8, 8, 4, 5, 11, 11,  # pelvis, left pelvis side, left thigh, shin, foot, toes
    8, 8, 8, 8,  # spine ×3, left clavicle
    0, 1, 9, 9, 9, 9,  # left upper arm, forearm, hand ×4
    13, 13, 13,  # neck, head ×2
    8, 2, 3, 10, 10, 10, 10,  # right clavicle, upper arm, forearm, hand ×4
    8, 6, 7, 12, 12,  # right pelvis side, thigh, shin, foot, toes
)

#: The template parts whose joint points are limb joints: part → (bone, 0 its head joint / 1 its tail).
LIMB_JOINT_PARTS = {
    10: ("upper_arm_l", 0), 11: ("forearm_l", 0), 12: ("forearm_l", 1),
    20: ("upper_arm_r", 0), 21: ("forearm_r", 0), 22: ("forearm_r", 1),
    2: ("thigh_l", 0), 3: ("shin_l", 0), 4: ("shin_l", 1),
    27: ("thigh_r", 0), 28: ("shin_r", 0), 29: ("shin_r", 1),
}


def is_template(parents) -> bool:
    """Whether a model's part tree is the template's (31 parts, the template's parents)."""
    return tuple(int(p) for p in parents) == TEMPLATE_PARENTS


#: The template's part tree (``HMCConfig.part_parents`` of the shipped models).
TEMPLATE_PARENTS = (-1, 0, 1, 2, 3, 4, 0, 6, 7, 8, 9, 10, 11, 12, 12, 14, 8, 16, 17, 8, 19, 20, 21, 22, 22, 24,
                    0, 26, 27, 28, 29)

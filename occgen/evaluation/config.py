"""``occgen eval``'s settings: the protocol and its photos, the models, the probes, the tables'
levels and steps, and how a pair is called."""

from __future__ import annotations

from dataclasses import dataclass

from ..core.config import Config, seed_setting, setting
from ..core.errors import ConfigError
from ..models.device import device_setting, precision_setting
from ..sim.template import MEASURES


@dataclass(frozen=True)
class EvalConfig(Config):
    takes_urls = frozenset({"pairs", "objects", "images", "apdc", "mr", "compare_mr"})
    protocol: str = setting(help="lfw: pairs.txt; cplfw: 'Name_N.jpg label' list; bin: an insightface .bin.",
                            kind="str", choices=("lfw", "cplfw", "bin"))
    pairs: str = setting(help="The pair list (pairs.txt, pairs_CPLFW.txt or the .bin file).", kind="path",
                         metavar="FILE")
    objects: str = setting(help="An objects folder with val-split objects, the probes' occluders.", kind="path",
                           metavar="DIR")
    images: str | None = setting(None, "Folder of the protocol's photos (lfw, cplfw); unaligned photos are aligned "
                                       "with dlib.", kind="path", metavar="DIR")
    recognizer: str | None = setting(None, "dlib (dlib's ResNet), sface (SFace, an ArcFace-family network; the "
                                           "sface extra) or onnx:PATH (an ArcFace-style ONNX model). All run "
                                           "offline. Default: the one the APDC checkpoint was trained on, else "
                                           "dlib.", kind="str", nonempty=True)
    apdc: str | None = setting(None, "APDC checkpoint (occgen train apdc).", kind="path", metavar="FILE")
    mr: str | None = setting(None, "MR checkpoint (occgen train mr).", kind="path", metavar="FILE")
    compare_mr: str | None = setting(None, "A second MR, evaluated on the same probes beside --mr (row "
                                           "apdc_mr_compare): say, one trained on trials along the label beside "
                                           "one trained on the APDC's trials.", kind="path", metavar="FILE")
    seed: int = seed_setting("Seed of the probes' occlusions (the same for every method).")
    steps: tuple[float, ...] = setting((4.0, 8.0, 12.0), "Step sizes of Table II, comma-separated: the fixed move of "
                                       "the APDC-only policies and the trial move of APDC + MR, in camera units. One "
                                       "Table II per step (the methods' order depends on it).", kind="floats", min=0,
                                       max=1000, min_open=True, aliases=("--step",))
    levels: tuple[float, ...] = setting((0.0, 0.3, 0.4, 0.5, 0.6), "Table I occlusion levels, comma-separated "
                                        "fractions.", kind="floats", min=0, max=1, max_open=True)
    occlusion_of: str | None = setting(None, "What the occlusion levels are fractions of: image (the whole "
                                              "112x112 crop: the measure under which Table I takes the paper's "
                                              "shape) or region (the face region). Default: the measure the APDC's "
                                              "training scenes were composed under, else image; a measure other "
                                              "than the APDC's is warned about. The probes' occluder sizes follow "
                                              "the APDC's training scenes when they were composed under the same "
                                              "measure, else compose's defaults for it.",
                                       kind="str", choices=MEASURES)
    spread: tuple[float, float] = setting((0.2, 0.6), "Table II occlusion range a:b.", kind="range", min=0, max=1,
                                          min_open=True, max_open=True)
    apdc_steps: tuple[int, ...] = setting((1, 2, 3), "Step counts of the APDC-only policies.", kind="record",
                                          cli=False)
    gain: tuple[float, float] | None = setting(None, "Range a:b of the probes' parallax gain (default: the APDC's "
                                                     "training scenes', else compose's default).", kind="range",
                                               min=0, max=1000, min_open=True)
    scale: tuple[float, float] | None = setting(None, "Range a:b of the probes' occluder extent (default: as --gain).",
                                                kind="range", min=0, max=10, min_open=True)
    mr_rounds: int = setting(3, "Rounds of the closed-loop policy apdc_mr_k (beyond the paper): after the full "
                                "method's two moves the APDC is asked again, up to this many rounds; 1 leaves it "
                                "out.", kind="int", min=1, max=10)
    occluders: tuple[int, int] = setting((1, 1), "Objects per probe, N or a range A-B, each from its own edge; their "
                                                 "union brings the face to the probe's level (as compose "
                                                 "--occluders).", kind="counts", min=1, max=3)
    mirror: bool = setting(False, "Add the mirrored image's embedding to each embedding.", kind="bool")
    apdc_mirror: bool = setting(False, "Beyond the paper: the APDC reads each view and its mirror (left and right "
                                       "swapped back) and its two reads are averaged: one more forward pass of the "
                                       "recognizer a call, no move.", kind="bool")
    axis_retry: bool = setting(True, "With a signed MR (train mr --signed): where it says the trial's axis does not "
                                     "clear the face, ask the APDC again from the trial's view, off that axis, for a "
                                     "second trial and move; --no-axis-retry keeps the sign alone.", kind="bool")
    centre_fallback: bool = setting(False, "When neither dlib detector finds a face, assume it at the photo's "
                                           "centre (for protocols whose photos are centred: LFW, CPLFW).",
                                    kind="bool")
    object_split: str = setting("val", "Split of the occluding objects.", kind="str", choices=("train", "val"),
                                option="--split", aliases=("--object-split",))
    max_pairs: int | None = setting(None, "Use N pairs (at least 20): half matched, half mismatched, taken evenly "
                                          "from the protocol's 10 folds.", kind="int", min=20, max=10 ** 8,
                                  metavar="N")
    threshold: str = setting("auto", "How each pair is called same or different: auto (the 10-fold protocol: each "
                                     "fold's threshold chosen on the other nine), a number (one fixed threshold on "
                                     "the squared distance of unit embeddings, 0 to 4, as a deployed robot uses "
                                     "one) or train (the one threshold train apdc chose on its training scenes, "
                                     "read from the APDC checkpoint).", kind="str", metavar="auto|VALUE|train")
    device: str = device_setting("the evaluation (the recognizer, the APDC and the MR)")
    precision: str = precision_setting("the recognizer (dlib; the APDC and the MR run in fp32)")
    recognizer_options: dict = setting(help="ONNX: how to feed the model (see occgen.recognizers).", kind="dict",
                                       cli=False, factory=dict)

    def check(self) -> None:
        steps = self.apdc_steps
        if isinstance(steps, (str, bytes)) or not hasattr(steps, "__iter__") or not tuple(steps) or \
                any(isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= 100 for k in steps):
            raise ConfigError("apdc_steps", steps, "must be step counts from 1 to 100")
        object.__setattr__(self, "apdc_steps", tuple(steps))
        if not isinstance(self.threshold, str):
            raise ConfigError("threshold", self.threshold, "must be auto, train or a number from 0 to 4")
        if self.threshold not in ("auto", "train"):
            try:
                value = float(self.threshold)
            except ValueError:
                raise ConfigError("threshold", self.threshold, "must be auto, train or a number from 0 to 4") from None
            if not 0 <= value <= 4:
                raise ConfigError("threshold", self.threshold, "must be from 0 to 4 (a squared distance of unit "
                                                               "embeddings)")
        if self.threshold == "train" and not self.apdc:
            raise ConfigError("threshold", self.threshold, "needs --apdc: the threshold is the APDC checkpoint's")

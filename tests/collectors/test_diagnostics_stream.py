"""diagnose-review streams its proposals: the same results as the all-in-memory list, one
proposal alive at a time."""

import gc
import weakref

import numpy as np

from pact_rl.collectors.diagnostics import ProposalFiles, diagnose_review, load_proposals, save_proposal
from pact_rl.collectors.review import ReviewAnswer, ReviewFault, Reviewer

H = (4, 8, 12, 16)
LABELS = ["AAAR", "AARR", "RRRR", "AAAA", "RAAA", "AAAA"]


class ByPixel(Reviewer):
    """Statuses from the proposal's number (its pixel value) and the condition; proposal 4 faults
    under current_only (so the common valid set is smaller than the set)."""

    def review(self, req):
        i = int(req.current["top"][0, 0, 0])
        if req.previews["top"].shape[0] == 0 and i == 4:
            raise ReviewFault("transport", "HTTP 503")
        s = "AARA"[(i + H.index(req.horizon)) % 4] if req.previews["top"].shape[0] else "AAAR"[H.index(req.horizon)]
        return ReviewAnswer(s, req.horizon if s != "A" else None, "pixel")


def write_set(root):
    for i, labels in enumerate(LABELS):
        img = np.full((3, 4, 4), i, np.uint8)
        save_proposal(root, instruction=f"proposal {i}", current={"top": img},
                      previews={"top": np.repeat(img[None], 16, 0)},
                      privileged=dict(task="t", variant="clean", action_mode="joint", episode_seed=i, step=0,
                                      sim_state=np.zeros(3), actions=np.zeros((16, 14))),
                      labels={h: ReviewAnswer(c, None if c == "A" else 4, "label") for h, c in zip(H, labels)},
                      name=f"{i:03d}")


def test_streamed_results_equal_the_in_memory_list(tmp_path):
    write_set(tmp_path)
    conditions = ("previews", "current_only")
    in_memory = diagnose_review(load_proposals(tmp_path), ByPixel(), conditions)
    streamed = diagnose_review(ProposalFiles(tmp_path), ByPixel(), conditions)
    generated = diagnose_review((p for p in ProposalFiles(tmp_path)), ByPixel(), conditions)
    assert streamed == in_memory == generated
    assert in_memory["proposals"] == 6 and in_memory["common_valid"] == 5
    assert in_memory["conditions"]["current_only"]["exceptions"] == 1


def test_proposals_are_read_one_at_a_time(tmp_path):
    write_set(tmp_path)
    alive: set[int] = set()  # proposals not yet garbage
    reviewed: set[int] = set()  # proposals the reviewer has been asked about
    snapshots = []  # (i, alive, reviewed) as proposal i is read

    def proposals():
        for i, p in enumerate(ProposalFiles(tmp_path)):
            gc.collect()
            snapshots.append((i, set(alive), set(reviewed)))
            alive.add(i)
            weakref.finalize(p, alive.discard, i)
            yield p
            del p

    class Watching(ByPixel):
        def review(self, req):
            reviewed.add(int(req.current["top"][0, 0, 0]))
            return super().review(req)

    diagnose_review(proposals(), Watching(), ("previews",))
    assert [i for i, _, _ in snapshots] == list(range(len(LABELS)))
    for i, live, rev in snapshots:
        assert rev == set(range(i)), (i, rev)  # read lazily: proposal i only after i - 1 was reviewed
        assert live <= {i - 1}, (i, live)  # at most the one being let go is still held
    assert len(ProposalFiles(tmp_path)) == len(LABELS)

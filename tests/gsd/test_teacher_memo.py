"""The teacher's evaluation memo: a repeated validation input is not recomputed, and nothing scored changes."""

import torch
from torch import nn

from mirage_gsd.gsd.module import GSDModule
from mirage_gsd.gsd.teacher_memo import CPU_BUDGET_MB, TeacherMemo, input_digest, teacher_is_constant


class Counting(nn.Module):
    def __init__(self):
        super().__init__()
        self.calls = 0

    def forward(self, images):
        self.calls += 1
        return images.mean(1, keepdim=True) * 2


def test_memo_computes_each_input_once_and_returns_its_answer():
    teacher, memo = Counting(), TeacherMemo()
    a, b = torch.rand(2, 3, 8, 8), torch.rand(2, 3, 8, 8)
    first = memo(teacher, a)
    again = memo(teacher, a.clone())
    other = memo(teacher, b)
    assert teacher.calls == 2
    assert (memo.hits, memo.misses) == (1, 2)
    assert torch.equal(first, again)
    assert torch.equal(other, teacher(b))
    nudged = a.clone()
    nudged[0, 0, 0, 0] = torch.nextafter(nudged[0, 0, 0, 0], torch.tensor(2.0))  # one ulp on one pixel
    memo(teacher, nudged)
    assert memo.misses == 3


def test_memo_keys_on_dtype_and_autocast():
    x = torch.rand(1, 3, 4, 4)
    assert input_digest(x) != input_digest(x.double())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        inside = input_digest(x)
    assert inside != input_digest(x)


def test_memo_budget():
    teacher = Counting()
    off = TeacherMemo(0)
    x = torch.rand(1, 3, 8, 8)
    off(teacher, x), off(teacher, x)
    assert teacher.calls == 2
    assert off.held == 0
    small = TeacherMemo(budget_mb=(64 * 4 * 1.5) / 2**20)  # room for one (1, 1, 8, 8) float32 answer
    small(teacher, x), small(teacher, x + 1), small(teacher, x + 1)
    assert small.held == 64 * 4
    assert teacher.calls == 5


def test_the_default_budget_holds_cpu_inputs_only():
    default, fixed = TeacherMemo(), TeacherMemo(64)
    assert default.budget(torch.device("cpu")) == CPU_BUDGET_MB * 2**20
    assert default.budget(torch.device("cuda", 0)) == 0  # the exact key costs about a forward there
    assert fixed.budget(torch.device("cuda", 0)) == fixed.budget(torch.device("cpu")) == 64 * 2**20


def _eval_batch(seed=0, batch=2, size=(42, 56)):
    g = torch.Generator().manual_seed(seed)
    h, w = size
    roi = torch.zeros(batch, 1, h, w)
    roi[:, :, 10:30, 15:40] = 1
    return {"id": [f"s{i}" for i in range(batch)], "full": torch.rand(batch, 3, h, w, generator=g),
            "crop": torch.rand(batch, 3, h, w, generator=g), "crop_roi": roi,
            "crop_box": torch.tensor([[8.0, 10.0, 36.0, 48.0]] * batch), "image_size": torch.tensor([[w, h]] * batch)}


def _train_one_step(module):
    from test_module import tiny_batch

    optimizer = torch.optim.SGD([p for p in module.parameters() if p.requires_grad], lr=0.5)
    module.training_step(tiny_batch(), 0).backward()
    optimizer.step()


def test_validation_rounds_reuse_the_teacher_and_score_the_same():
    torch.manual_seed(0)
    memo_on = GSDModule(lora={"r": 4, "alpha": 8})
    torch.manual_seed(0)
    memo_off = GSDModule(lora={"r": 4, "alpha": 8}, teacher_memo_mb=0)
    calls = {"n": 0}
    hook = memo_on.student.register_forward_hook(lambda *_: calls.__setitem__("n", calls["n"] + 1))
    batch = _eval_batch()
    for round_ in range(2):
        calls["n"] = 0
        memo_on.eval(), memo_off.eval()  # as Lightning's validation loop: the LoRA dropout off
        with torch.no_grad():
            on = memo_on._eval_step(batch, "val")
            off = memo_off._eval_step(batch, "val")
        # the LoRA teacher is the student's network with its adapters off: 2 student + 2 teacher passes, then 2
        assert calls["n"] == (4 if round_ == 0 else 2)
        for who in ("student", "teacher"):
            for a, b in zip(on[who], off[who], strict=True):
                assert torch.equal(a, b)
        memo_on.train(), memo_off.train()
        torch.manual_seed(round_)
        _train_one_step(memo_on)
        torch.manual_seed(round_)
        _train_one_step(memo_off)
    hook.remove()
    # training moved the student, not the teacher: the memo's answer is what the teacher computes now
    memo_on._teacher_memo.clear()
    memo_on.eval()
    with torch.no_grad():
        fresh = memo_on._eval_step(batch, "val")
    assert torch.equal(fresh["teacher"][0], on["teacher"][0])
    assert not torch.equal(fresh["student"][0], on["student"][0])
    assert memo_off._teacher_memo.held == 0


def test_new_weights_or_dtype_forget_the_memo():
    module = GSDModule(lora={"r": 4, "alpha": 8})
    module._eval_step(_eval_batch(), "val")
    assert module._teacher_memo.held > 0
    module.load_state_dict(module.state_dict())
    assert module._teacher_memo.held == 0
    module._eval_step(_eval_batch(), "val")
    module.double().float()
    assert module._teacher_memo.held == 0


def test_a_lora_teacher_with_batch_norm_is_not_memoized():
    plain = nn.Sequential(nn.Conv2d(3, 4, 3), nn.ReLU())
    normed = nn.Sequential(nn.Conv2d(3, 4, 3), nn.BatchNorm2d(4))

    class LoRATeacher(nn.Module):
        frozen = None

    class CopyTeacher(nn.Module):
        frozen = normed

    assert teacher_is_constant(LoRATeacher(), plain)
    assert not teacher_is_constant(LoRATeacher(), normed)  # the student's training forward moves the statistics
    assert teacher_is_constant(CopyTeacher(), normed)  # a frozen copy never trains


def test_a_test_run_hands_its_answers_to_a_callback_and_a_new_run_forgets_them():
    """evaluation_networks: after the test loop, a callback's second pass over the same instances is
    answered from the memos (no forward), with the loop's own answers; the next test run recomputes."""
    torch.manual_seed(0)
    module = GSDModule(lora={"r": 4, "alpha": 8})
    calls = {"n": 0}
    hook = module.student.register_forward_hook(lambda *_: calls.__setitem__("n", calls["n"] + 1))
    batch = _eval_batch()
    module.eval()
    module.on_test_start()
    with torch.no_grad():
        module._eval_step(batch, "test")
        assert calls["n"] == 4  # student and (LoRA) teacher on both views
        networks = module.evaluation_networks()
        again = {who: networks[who](batch["full"]) for who in ("teacher", "student")}
    assert calls["n"] == 4
    with torch.no_grad():  # what a fresh pass gives
        assert torch.equal(again["teacher"], module.teacher(batch["full"]))
        assert torch.equal(again["student"], module.student(batch["full"]))
    module.train()
    _train_one_step(module)
    module.eval()
    module.on_test_start()  # new weights, a new run: the student's old answers are gone
    with torch.no_grad():
        fresh = module.evaluation_networks()["student"](batch["full"])
        assert torch.equal(fresh, module.student(batch["full"]))
    assert not torch.equal(fresh, again["student"])
    hook.remove()

"""The paper's evidence: Tables 1-4, transcribed number for number from its text.

Source: "SelfDreamer: Dual-Prototypical Regularization for Frame-Masked Model-Based Reinforcement
Learning", section 4 (Experiments), Tables 1, 2, 3 and 4. The text the project holds
(shared/paper/000_aaa04f613ce5935e.txt) prints no arXiv id, venue or authors, so none is given here.
tests/test_reproduce.py re-reads that text, when present, and checks every number below against it.

What the text says about the protocol (section 4, "Evaluation Protocol"): every model trains for
1M env steps (500K policy steps at action repeat 2); the eval return is computed every 10K steps,
averaged over 10 episodes; a table holds the final return, mean ± std over runs. What it does not
say, and so is not invented here:
- how many seeds (runs) make each mean ± std, nor whether the std is over seeds with ddof 0 or 1;
- the frame-masking period of Table 4: section 4 lists three setups, (1) standard DMC, (2)
  frame-masked DMC with P = 2 and 3, (3) natural backgrounds "in line with Nguyen et al. (2021)",
  and masking is named only for (2). Table 4 is read as setup (3) alone, P = 1 (PERIOD_STATED);
- which videos: "random natural videos" (Nguyen et al. 2021 and DreamerPro use Kinetics-400
  "driving car" clips; shared/notes/dreamerpro-reference.md section 8).
In Table 4 the task Cartpole Swingup Sparse is replaced by Cartpole Swingup (as the text says).
The paper prints SelfDreamer's column in bold in every row, and in Table 4 TPC's Reacher Easy too.
"""
from __future__ import annotations

SOURCE = ("SelfDreamer: Dual-Prototypical Regularization for Frame-Masked Model-Based Reinforcement "
          "Learning, section 4 (no arXiv id is printed in the paper's text)")
PAPER_ENV_STEPS = 1_000_000
PAPER_EVAL_EVERY = 10_000
PAPER_EVAL_EPISODES = 10

ALGOS = ("dreamer", "tpc", "dreamerpro", "selfdreamer")       # the tables' column order (agent.algo)
ALGO_NAMES = {"dreamer": "Dreamer", "tpc": "TPC", "dreamerpro": "DreamerPro", "selfdreamer": "SelfDreamer"}
TASK_NAMES = {"cartpole_swingup_sparse": "Cartpole Swingup Sparse", "cartpole_swingup": "Cartpole Swingup",
              "cheetah_run": "Cheetah Run", "cup_catch": "Cup Catch", "finger_spin": "Finger Spin",
              "reacher_easy": "Reacher Easy", "walker_run": "Walker Run"}   # env.task -> the paper's name


def _rows(text: str) -> dict[str, dict[str, tuple[int, int]]]:
    """'task: m s, m s, m s, m s' lines (Dreamer, TPC, DreamerPro, SelfDreamer) -> {task: {algo: (m, s)}}."""
    out = {}
    for line in text.strip().splitlines():
        task, cells = line.split(":")
        pairs = [tuple(int(v) for v in cell.split()) for cell in cells.split(",")]
        assert len(pairs) == len(ALGOS) and all(len(p) == 2 for p in pairs), line
        out[task.strip()] = dict(zip(ALGOS, pairs))
    return out


# Each table: its caption as printed, the setup it measures, and {task: {algo: (mean, std)}} in the
# paper's row order. "natural_background": the DMC background replaced by natural videos.
TABLES: dict[int, dict] = {
    1: {"caption": "Final performance in standard DMC.",
        "period": 1, "period_stated": True, "natural_background": False,
        "results": _rows("""
            cartpole_swingup_sparse: 810 39, 811 20, 792 29, 837 5
            cheetah_run:             755 208, 713 37, 892 11, 901 11
            cup_catch:               679 410, 926 26, 957 7, 958 3
            finger_spin:             553 305, 663 218, 527 78, 744 138
            reacher_easy:            849 75, 487 112, 930 30, 962 12
            walker_run:              649 162, 175 16, 620 76, 778 18""")},
    2: {"caption": "Final performance in frame-masked DMC (2x less state signals).",
        "period": 2, "period_stated": True, "natural_background": False,
        "results": _rows("""
            cartpole_swingup_sparse: 831 14, 831 7, 788 30, 837 2
            cheetah_run:             875 18, 787 66, 795 111, 881 16
            cup_catch:               724 322, 950 10, 959 12, 960 4
            finger_spin:             646 199, 939 21, 973 7, 977 2
            reacher_easy:            845 78, 331 65, 969 7, 969 2
            walker_run:              264 94, 132 49, 616 73, 698 17""")},
    3: {"caption": "Final performance in frame-masked DMC (3x less state signals).",
        "period": 3, "period_stated": True, "natural_background": False,
        "results": _rows("""
            cartpole_swingup_sparse: 818 29, 742 74, 767 24, 822 19
            cheetah_run:             806 103, 717 94, 803 54, 858 4
            cup_catch:               946 11, 939 5, 954 6, 954 4
            finger_spin:             771 189, 584 39, 683 190, 813 110
            reacher_easy:            815 49, 380 24, 942 39, 956 13
            walker_run:              100 54, 87 27, 406 9, 471 24""")},
    4: {"caption": "Final performance in natural background DMC.",
        "period": 1, "period_stated": False, "natural_background": True,
        "results": _rows("""
            cartpole_swingup:        123 26, 567 60, 636 95, 731 51
            cheetah_run:             26 8, 349 53, 356 15, 404 21
            cup_catch:               57 51, 536 93, 555 91, 661 29
            finger_spin:             2 2, 309 24, 801 233, 916 38
            reacher_easy:            101 47, 705 97, 672 168, 701 23
            walker_run:              39 1, 149 11, 383 41, 409 11""")},
}
BOLD = {1: {(t, "selfdreamer") for t in TABLES[1]["results"]},
        2: {(t, "selfdreamer") for t in TABLES[2]["results"]},
        3: {(t, "selfdreamer") for t in TABLES[3]["results"]},
        4: {(t, "selfdreamer") for t in TABLES[4]["results"]} | {("reacher_easy", "tpc")}}


def table_tasks(number: int) -> tuple[str, ...]:
    return tuple(TABLES[number]["results"])


def paper_cell(number: int, task: str, algo: str) -> tuple[int, int]:
    """(mean, std) the paper reports."""
    return TABLES[number]["results"][task][algo]

"""One Model from several Python threads: right answers, and the GIL released meanwhile."""

import threading
import time

import numpy as np

from conftest import IMAGES


def test_two_threads_embedding_at_once_get_right_answers(model):
    rng = np.random.default_rng(7)
    batches = [rng.integers(0, 256, size=(6, 64, 64, 3), dtype=np.uint8) for _ in range(2)]
    texts = [["open the drawer", "pick up the cup"], ["wipe the table", "close the door"]]
    want = [(model.encode_image(b), model.encode_text(t)) for b, t in zip(batches, texts)]
    got, errors = [None, None], []
    start = threading.Barrier(2)

    def work(i):
        try:
            start.wait()
            for _ in range(3):
                got[i] = (model.encode_image(batches[i]), model.encode_text(texts[i]))
                np.testing.assert_array_equal(got[i][0], want[i][0])
                np.testing.assert_array_equal(got[i][1], want[i][1])
        except Exception as e:  # reported below, with the thread
            errors.append((i, e))

    threads = [threading.Thread(target=work, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert not np.allclose(want[0][0], want[1][0])


def test_device_work_releases_the_gil(model):
    frames = [str(IMAGES[i % 3]) for i in range(240)]
    model.encode_image(frames[:2])  # pipelines compiled
    entered, times = threading.Event(), {}

    def embed():
        entered.set()
        model.encode_image(frames, batch_size=16)
        times["call_done"] = time.perf_counter()

    worker = threading.Thread(target=embed)
    worker.start()
    entered.wait()
    # Python work in this thread while the other one is inside encode_image: had the call held
    # the GIL, none of it could run until the call returned.
    for _ in range(10):
        time.sleep(0.002)
    times["main_done"] = time.perf_counter()
    worker.join()
    assert times["main_done"] < times["call_done"], times

"""Binary features of pictures and the mission's descriptor database.

- :mod:`dmarl.features.cv`: ORB (256-bit, BRIEF family) extraction, JPEG/PNG codecs and the
  ``cv2.BFMatcher`` baseline; the only module of dmarl that imports cv2.
- :mod:`dmarl.features.novelty`: :class:`~dmarl.features.novelty.DescriptorDatabase`, the exact
  Hamming novelty test behind the reward (numpy, faiss).

Nothing is imported here, so ``import dmarl.features.novelty`` does not load OpenCV.
See docs/features.md for the descriptor, the novelty rule, its speed and the threshold choice.
"""

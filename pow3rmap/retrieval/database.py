"""The keyframe retrieval database: ASMK with binary residuals over a fixed codebook (docs/backend.md §Retrieval).

Built on the ``asmk`` package's machinery: `asmk.codebook.Codebook` (nearest visual words through a
faiss ``IndexFlatL2``), `asmk.kernel.ASMKKernel` (residual aggregation per visual word, binarised
and packed; Hamming similarity) and `asmk.inverted_file.IVF` (the inverted file). Parameters as in
MASt3R-SLAM's use of ASMK: database multiple assignment 1, query multiple assignment 5, binary
residuals, similarity threshold 0, exponent α = 3, no IDF. The score of database image j for query q is

    s(q, j) = Σ_{w ∈ W_q ∩ W_j} σ(b_q(w), b_j(w)) / sqrt(|W_j|) / sqrt(|W_q|),
    σ = max(0, 1 − 2·hamming/d)³ (terms with 1 − 2·hamming/d < 0 dropped),

with W the set of distinct visual words of an image and b(w) the sign bits of the sum of residuals
(descriptor − centroid) of the descriptors assigned to w.

Image ids are the caller's (keyframe indices), not an internal counter: the IVF's own consecutive slots
are mapped to the ids given to `add`, so a query returns exactly the ids that were added, whatever
order or gaps they come in.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from .codebook import Codebook
from .features import LocalFeatures

DATABASE_ASSIGNMENT = 1
QUERY_ASSIGNMENT = 5
ALPHA = 3.0
SIMILARITY_THRESHOLD = 0.0


class RetrievalDatabase:
    """An incrementally built ASMK inverted file over the images (keyframes) added so far."""

    def __init__(self, codebook: Codebook, *, query_assignment: int = QUERY_ASSIGNMENT,
                 database_assignment: int = DATABASE_ASSIGNMENT, alpha: float = ALPHA,
                 similarity_threshold: float = SIMILARITY_THRESHOLD):
        from asmk import codebook as asmk_codebook
        from asmk import index as asmk_index
        from asmk import inverted_file as asmk_ivf
        from asmk import kernel as asmk_kernel

        self.codebook = codebook
        # More assignments than words would make faiss return -1 labels: a tiny codebook assigns all it has.
        self.query_assignment = min(int(query_assignment), codebook.size)
        self.database_assignment = min(int(database_assignment), codebook.size)
        self.alpha = float(alpha)
        self.similarity_threshold = float(similarity_threshold)
        self._words = asmk_codebook.Codebook(asmk_index.FaissL2Index(), size=codebook.size)
        self._words.index(np.ascontiguousarray(codebook.centroids, dtype=np.float32))
        self._kernel = asmk_kernel.ASMKKernel(self._words, binary=True)
        self._ivf = asmk_ivf.IVF.initialize_empty(codebook_size=codebook.size, use_idf=False)
        self._slot_ids: list[int] = []  # IVF slot → caller's image id
        self._id_slots: dict[int, int] = {}

    # -- contents ----------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._slot_ids)

    def __contains__(self, image_id: int) -> bool:
        return int(image_id) in self._id_slots

    @property
    def ids(self) -> tuple[int, ...]:
        """Image ids in the order they were added."""
        return tuple(self._slot_ids)

    # -- building ----------------------------------------------------------------------------------

    def add(self, image_id: int, features: LocalFeatures) -> None:
        """Insert one image under the caller's ``image_id`` (e.g. its keyframe index)."""
        self.add_batch([(image_id, features)])

    def add_batch(self, items: Iterable[tuple[int, LocalFeatures]]) -> None:
        """Insert several images at once (quantised and aggregated in one go; same scores as one by one)."""
        items = list(items)
        ids = [self._new_id(image_id, others=[i for i, _ in items[:n]]) for n, (image_id, _) in enumerate(items)]
        descriptors = [self._whitened(features) for _, features in items]
        slots = np.concatenate([np.full(len(d), len(self) + n, dtype=np.int64) for n, d in enumerate(descriptors)])
        stacked = np.concatenate(descriptors) if descriptors else np.zeros((0, self.codebook.out_dim), np.float32)
        if len(stacked):
            quantized = self._words.quantize(stacked, slots, multiple_assignment=self.database_assignment)
            aggregated = self._kernel.aggregate(*quantized)
            self._ivf.add(*aggregated)
        for image_id in ids:  # an image without features takes a slot too: it is in the database, scoring 0
            self._id_slots[image_id] = len(self._slot_ids)
            self._slot_ids.append(image_id)

    # -- querying ----------------------------------------------------------------------------------

    def scores(self, features: LocalFeatures) -> dict[int, float]:
        """ASMK score of every database image for the query ``features`` ({image id: score})."""
        if not len(self):
            return {}
        per_slot = self._slot_scores(features)
        return {image_id: float(per_slot[slot]) for slot, image_id in enumerate(self._slot_ids)}

    def query(self, features: LocalFeatures, k: int, min_score: float, exclude: Iterable[int] = ()) -> list[tuple[int, float]]:
        """The best ``k`` images with score > ``min_score``, never one of ``exclude``: [(id, score)], best first.

        Ties are broken by the order the images were added (older first). An empty database, or a query
        without features, gives [].
        """
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        if not len(self):
            return []
        per_slot = self._slot_scores(features)
        excluded = {int(i) for i in exclude}
        order = np.argsort(-per_slot, kind="stable")
        hits: list[tuple[int, float]] = []
        for slot in order:
            score = float(per_slot[slot])
            if not score > min_score:
                break
            image_id = self._slot_ids[slot]
            if image_id in excluded:
                continue
            hits.append((image_id, score))
            if len(hits) == k:
                break
        return hits

    # -- helpers -----------------------------------------------------------------------------------

    def _slot_scores(self, features: LocalFeatures) -> np.ndarray:
        """(len(self),) float64 scores per IVF slot."""
        scores = np.zeros(len(self), dtype=np.float64)
        descriptors = self._whitened(features)
        if not len(descriptors) or self._ivf.n_images == 0:
            return scores
        quantized = self._words.quantize(descriptors, multiple_assignment=self.query_assignment)
        aggregated = self._kernel.aggregate_image(*quantized)

        def similarity(qvec, vecs, image_ids):
            return self._kernel.similarity(qvec, vecs, image_ids, alpha=self.alpha,
                                           similarity_threshold=self.similarity_threshold)

        ranks, values = self._ivf.search(*aggregated, similarity_func=similarity, topk=self._ivf.n_images)
        scores[np.asarray(ranks, dtype=np.int64)] = values
        return scores

    def _whitened(self, features: LocalFeatures) -> np.ndarray:
        if features.kind != self.codebook.kind:
            raise ValueError(f"{features.kind} features cannot be indexed with a {self.codebook.kind} codebook")
        if features.whitened:
            d = np.asarray(features.descriptors, dtype=np.float32)
            if d.ndim != 2 or d.shape[1] != self.codebook.out_dim:
                raise ValueError(f"whitened descriptors {d.shape} do not fit the codebook's d = {self.codebook.out_dim}")
            return np.ascontiguousarray(d)
        return np.ascontiguousarray(self.codebook.whiten(features.descriptors))

    def _new_id(self, image_id: int, others: Sequence[int]) -> int:
        if isinstance(image_id, bool) or not isinstance(image_id, (int, np.integer)):
            raise TypeError(f"image ids are integers, got {image_id!r}")
        image_id = int(image_id)
        if image_id in self._id_slots or image_id in others:
            raise ValueError(f"image id {image_id} is already in the retrieval database")
        return image_id

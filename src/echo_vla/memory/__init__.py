"""Long-term memory: entries, the entailment-cone tree, retrievers, consolidation, durable store
(Sec. 3.2, 3.3, App. B, C.1). See docs/memory.md."""

from .beam import TreeView
from .builder import ConeTreeConfig, opens_new_branch, violation_ratio
from .consolidation import BackgroundConsolidator
from .entry import EntryList, EntryTable, MemoryEntry, SearchResult, StringColumn, new_entry_id
from .live import LiveConeTree
from .retrieval import (
    ConeTreeRetriever,
    EuclideanKNN,
    HyperbolicKNN,
    OutcomeRetriever,
    Retriever,
    outcome_rows,
)
from .store import ConsolidationReport, MemoryBank
from .tree import ConeTree, NodeInfo

__all__ = [
    "MemoryEntry",
    "SearchResult",
    "EntryTable",
    "StringColumn",
    "new_entry_id",
    "ConeTree",
    "TreeView",
    "ConeTreeConfig",
    "LiveConeTree",
    "NodeInfo",
    "opens_new_branch",
    "violation_ratio",
    "ConeTreeRetriever",
    "HyperbolicKNN",
    "EuclideanKNN",
    "OutcomeRetriever",
    "outcome_rows",
    "Retriever",
    "MemoryBank",
    "ConsolidationReport",
    "BackgroundConsolidator",
    "EntryList",
]

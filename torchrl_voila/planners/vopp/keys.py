"""Vectorised find-or-insert of ``int64`` keys: a bucketed two-choice hash table.

VOPP looks up observation children by the key ``edge * K + observation_key`` once per search
level, for thousands of simulations at a time. A sorted key array would have to be re-sorted
or merged on every insert (cost proportional to the whole tree per level); this table costs
work proportional to the number of keys looked up, with no Python loop over keys or probes:

* ``num_buckets`` rows of ``bucket_width`` slots; a key may live in one of two buckets
  (two multiplicative hashes). ``find`` compares a key with both rows at once.
* ``insert`` puts each new key into the less-filled of its two buckets; keys of one batch that
  pick the same bucket take consecutive slots (rank from one stable sort of the batch). A
  bucket that would overflow makes the batch fail as a whole (nothing is written); the caller
  then rehashes into twice the buckets (:func:`grow_table`) and retries. With two choices and a
  load factor kept under one half this is rare.

Keys must be non-negative; :data:`EMPTY` (-1) marks a free slot.
"""
from __future__ import annotations

import torch
from tensordict import tensorclass

from torchrl_voila.planners.vopp import sorting

__all__ = [
    "EMPTY",
    "KeyTable",
    "empty_table",
    "ensure_table_capacity",
    "grow_table",
    "insert_or_grow",
    "table_find",
    "table_insert",
]

#: Marker of an empty slot (and of "not found").
EMPTY = -1

# Two odd 64-bit multipliers (golden ratio and a murmur constant), as signed int64.
_MULTIPLIER_1 = 0x9E3779B97F4A7C15 - (1 << 64)
_MULTIPLIER_2 = 0xC2B2AE3D27D4EB4F - (1 << 64)


@tensorclass
class KeyTable:
    """Slots ``[num_buckets, bucket_width]`` of keys and values, and each bucket's fill."""

    slot_keys: torch.Tensor
    slot_values: torch.Tensor
    bucket_fill: torch.Tensor

    @property
    def num_buckets(self) -> int:
        return self.slot_keys.shape[0]

    @property
    def bucket_width(self) -> int:
        return self.slot_keys.shape[1]


def empty_table(min_items: int, *, bucket_width: int = 16, device=None) -> KeyTable:
    """A table with room for at least ``min_items`` keys at load factor one half.

    Examples:
        >>> table = empty_table(100)
        >>> table.num_buckets, table.bucket_width
        (16, 16)
    """
    num_buckets = 1
    while num_buckets * bucket_width < 2 * max(int(min_items), 1):
        num_buckets *= 2
    return KeyTable(
        slot_keys=torch.full((num_buckets, bucket_width), EMPTY, dtype=torch.long, device=device),
        slot_values=torch.full((num_buckets, bucket_width), EMPTY, dtype=torch.long, device=device),
        bucket_fill=torch.zeros(num_buckets, dtype=torch.long, device=device),
        batch_size=[],
    )


def _buckets(keys: torch.Tensor, num_buckets: int) -> tuple[torch.Tensor, torch.Tensor]:
    # Multiplicative hashing keeps the top bits of the (wrapping) product: well mixed even for
    # keys that differ only in their low bits (children of one edge).
    bits = max(num_buckets.bit_length() - 1, 0)
    if bits == 0:
        zero = torch.zeros_like(keys)
        return zero, zero
    mask = num_buckets - 1
    first = ((keys * _MULTIPLIER_1) >> (64 - bits)) & mask
    second = ((keys * _MULTIPLIER_2) >> (64 - bits)) & mask
    return first, second


def table_find(table: KeyTable, keys: torch.Tensor) -> torch.Tensor:
    """Values stored under ``keys`` (``int64[N]``), :data:`EMPTY` where a key is absent.

    Examples:
        >>> table = empty_table(8)
        >>> table_insert(table, torch.tensor([5, 123456789]), torch.tensor([0, 1]))
        True
        >>> table_find(table, torch.tensor([123456789, 7, 5])).tolist()
        [1, -1, 0]
    """
    num, width = keys.numel(), table.bucket_width
    rows = torch.cat(_buckets(keys, table.num_buckets))
    # Both candidate buckets of every key, [2N, width]; a key is stored in one slot at most
    # (the two buckets may be the same one, hence a max over the two below). Only the first
    # matching slot's value is read (not both rows of values: half the memory traffic).
    hit = (table.slot_keys.index_select(0, rows).view(2, num, width) == keys.view(1, num, 1)).view(2 * num, width)
    slot = hit.view(torch.uint8).argmax(1)
    found = hit.gather(1, slot.unsqueeze(1)).squeeze(1)
    value = table.slot_values.view(-1).index_select(0, rows.mul_(width).add_(slot))
    return value.masked_fill_(~found, EMPTY).view(2, num).amax(0)


def table_insert(table: KeyTable, keys: torch.Tensor, values: torch.Tensor) -> bool:
    """Insert distinct, absent ``keys`` with ``values``; False (table unchanged) on overflow."""
    if keys.numel() == 0:
        return True
    num, width = keys.numel(), table.bucket_width
    first, second = _buckets(keys, table.num_buckets)
    fill = table.bucket_fill
    bucket = torch.where(fill.index_select(0, second) < fill.index_select(0, first), second, first)
    # Rank of each key among the batch keys that chose the same bucket.
    sorted_bucket, order = sorting.stable_sort(bucket, table.num_buckets)
    position = torch.arange(num, device=keys.device)
    is_start = torch.ones(num, dtype=torch.bool, device=keys.device)
    torch.ne(sorted_bucket[1:], sorted_bucket[:-1], out=is_start[1:])
    group_start = torch.cummax(position * is_start, 0).values
    rank = torch.empty_like(position).index_copy_(0, order, position - group_start)
    slot = fill.index_select(0, bucket).add_(rank)
    if bool((slot >= width).any()):
        return False
    flat = bucket.mul(width).add_(slot)
    table.slot_keys.view(-1).index_copy_(0, flat, keys)
    table.slot_values.view(-1).index_copy_(0, flat, values)
    fill.index_add_(0, bucket, torch.ones_like(bucket))
    return True


def grow_table(table: KeyTable) -> KeyTable:
    """A table with twice the buckets holding the same entries."""
    num_buckets = table.num_buckets
    while True:
        num_buckets *= 2
        new = empty_table(num_buckets * table.bucket_width // 2, bucket_width=table.bucket_width,
                          device=table.slot_keys.device)
        used = table.slot_keys != EMPTY
        if table_insert(new, table.slot_keys[used], table.slot_values[used]):
            return new


def ensure_table_capacity(table: KeyTable, num_items: int) -> KeyTable:
    """Grow ``table`` until ``num_items`` keys fit at load factor one half."""
    while num_items * 2 > table.num_buckets * table.bucket_width:
        table = grow_table(table)
    return table


def insert_or_grow(
    table: KeyTable, keys: torch.Tensor, values: torch.Tensor, num_items: int | None = None
) -> KeyTable:
    """Insert distinct, absent ``keys``; returns the (possibly regrown) table.

    ``num_items`` is the number of keys already stored, when the caller knows it (it saves a
    pass over the buckets).

    Examples:
        >>> table = insert_or_grow(empty_table(1), torch.arange(100) * 7, torch.arange(100))
        >>> table_find(table, torch.tensor([693, 694])).tolist()
        [99, -1]
    """
    if num_items is None:
        num_items = int(table.bucket_fill.sum())
    table = ensure_table_capacity(table, num_items + keys.numel())
    while not table_insert(table, keys, values):
        table = grow_table(table)
    return table

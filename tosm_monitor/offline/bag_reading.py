"""
Read recorded messages from rosbag2 bags and bare MCAP files, salvaging damaged ones.

Intact bags are read with rosbags (``AnyReader``, the Jazzy typestore plus every message
definition embedded in the bag).  A truncated or corrupt MCAP file that rosbags cannot open
is read by ``salvage_mcap``, record by record, up to the first damaged record: every message
before the damage is recovered, and where the reading stopped is reported; a chunk whose CRC
does not match is left out whole (``BagMessages.lost``).  A split bag (several files) that
rosbags refuses whole — a later file cut short by a recorder that crashed, or missing — is
read file by file (``_split_bag``), and each file that could not be read is named.  AnyReader
refuses an intact bag whose definitions it cannot all parse — service events
(``*/_service_event``, which Jazzy's recorder can record, carry a ``.srv`` text), a custom
type's broken definition: such a bag is read without those topics (``_plain_reader``),
their messages counted in ``BagMessages.skipped``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import heapq
from pathlib import Path
import struct
from typing import Callable, Dict, Iterator, List, NamedTuple, Optional, Sequence, Set, Tuple
import zlib

from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader as Rosbag2Reader
from rosbags.typesys import get_types_from_idl, get_types_from_msg, get_typestore, Stores

__all__ = ['absolute_topic', 'BagMessages', 'is_service_event', 'open_bag', 'RawMessage',
           'salvage_mcap']

MCAP_MAGIC = b'\x89MCAP0\r\n'
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_DATA_END = 0x03, 0x04, 0x05, 0x06, 0x0F
_SALVAGED = 'the salvage reader read the rest'


class RawMessage(NamedTuple):
    """One recorded message: topic, ROS type name, log time [ns] and CDR bytes."""

    topic: str
    msgtype: str
    log_time: int
    data: bytes


@dataclass
class BagMessages:
    """
    An opened bag: its topics and an iterator over its messages in time order.

    Attributes
    ----------
    topics
        Topic name -> message type, for every topic in the bag.
    counts
        Topic name -> number of messages the bag's index announces (None if unknown).
    messages
        Call with a set of topics to iterate over their messages.
    deserialize
        Turn (data, msgtype) into a message object.
    stopped
        Set when the bag could not be read to its end: where and why.
    salvaged
        True if the file was read by the salvage reader.
    typestore
        The rosbags typestore holding the bag's message definitions.
    skipped
        Topic -> messages of the topics left out, not scored: service events, and topics
        whose definitions rosbags cannot parse.
    service_events
        The topics of ``skipped`` that are service events (``is_service_event``: by name or
        by type).
    qos
        Topic -> its recorder's offered QoS profiles (rosbags ``Qos``; empty if unknown),
        for a copy that keeps them (a latched ``/tf_static`` stays transient-local).
    lost
        Spans of log time whose messages were left out as corrupt (a chunk whose CRC does
        not match): ``(start, end)`` [ns], with ``stopped`` naming the cause.

    """

    topics: Dict[str, str]
    counts: Dict[str, Optional[int]]
    messages: Callable[[Sequence[str]], Iterator[RawMessage]]
    deserialize: Callable[[bytes, str], object]
    close: Callable[[], None]
    typestore: object = None
    stopped: Optional[str] = None
    salvaged: bool = False
    skipped: Dict[str, int] = field(default_factory=dict)
    service_events: Set[str] = field(default_factory=set)
    qos: Dict[str, list] = field(default_factory=dict)
    lost: List[Tuple[int, int]] = field(default_factory=list)


def absolute_topic(name: str) -> str:
    """
    Return a recorded topic's name made absolute.

    A recorder may store a relative name (``joint_data``); in ROS it is the topic in the root
    namespace, ``/joint_data``, as the node's relative topic parameters resolve, so that is how
    the readers name it (``topics``, ``RawMessage.topic``) and how topics are selected.
    """
    return name if name.startswith('/') else '/' + name


def is_service_event(topic: str, msgtype: str) -> bool:
    """Return True for a service-event topic (rosbag2's rule: its name and its type)."""
    return topic.endswith('/_service_event') or ('/srv/' in msgtype
                                                 and msgtype.endswith('_Event'))


def _qos(connections, named: Dict[str, str]) -> Dict[str, list]:
    """Return each topic's offered QoS profiles (its first connection's) from rosbags."""
    profiles: Dict[str, list] = {}
    for connection in connections:
        offered = list(getattr(connection.ext, 'offered_qos_profiles', None) or [])
        profiles.setdefault(named[connection.topic], offered)
    return profiles


def _registered(connection, typestore) -> bool:
    """Register a connection's type from its definition (as AnyReader); False if it fails."""
    if connection.msgtype in typestore.types:
        return True
    try:
        definition = connection.msgdef
        text = definition.data if hasattr(definition, 'data') else str(definition)
        idl = getattr(getattr(definition, 'format', None), 'name', '') == 'IDL'
        typestore.register(get_types_from_idl(text) if idl
                           else get_types_from_msg(text, connection.msgtype))
    except Exception:  # noqa: BLE001 (rosbags raises several types for a bad definition)
        return False
    return connection.msgtype in typestore.types


def _from_reader(reader, connections, deserialize, typestore, damaged, **fields
                 ) -> BagMessages:
    """
    Return the BagMessages of an open rosbags reader's ``connections``, topics made absolute.

    ``damaged(result, wanted, yielded, error)`` is what reading does when the storage fails
    after ``yielded`` messages (an iterator of the messages it can still give); ``fields``
    the other BagMessages fields (``skipped``).
    """
    named = {c.topic: absolute_topic(c.topic) for c in reader.connections}
    counts: Dict[str, Optional[int]] = {}
    for connection in connections:
        topic = named[connection.topic]
        counts[topic] = (counts.get(topic) or 0) + connection.msgcount
    result = BagMessages({named[c.topic]: c.msgtype for c in connections}, counts,
                         lambda wanted: iter(()), deserialize, reader.close, typestore,
                         qos=_qos(connections, named), **fields)

    def messages(wanted: Sequence[str]) -> Iterator[RawMessage]:
        chosen = [c for c in connections if named[c.topic] in wanted]
        if not chosen:           # rosbags reads every topic for an empty list
            return
        yielded = 0
        try:
            make = RawMessage._make        # a little faster than RawMessage(...) per message
            for connection, timestamp, data in reader.messages(connections=chosen):
                yield make((named[connection.topic], connection.msgtype, timestamp, data))
                yielded += 1
        except Exception as error:  # noqa: BLE001 (damaged storage: rosbags raises several)
            yield from damaged(result, wanted, yielded, error)

    result.messages = messages
    return result


def _plain_reader(path: Path, typestore) -> Optional[BagMessages]:
    """
    Open an intact bag that rosbags' AnyReader refuses for some definitions; or None.

    rosbags' plain rosbag2 reader opens it (it parses no definition); the definitions are
    registered here as AnyReader would, and the topics whose definitions do not parse, or
    that are service events, are left out and counted.  None if the bag cannot be opened so
    or no topic had to be left out (the refusal has another cause: damage).
    """
    try:
        reader = Rosbag2Reader(path)
        reader.open()
    except Exception:  # noqa: BLE001 (any failure: the caller reports the first error)
        return None
    events = [c for c in reader.connections if is_service_event(c.topic, c.msgtype)
              or not _registered(c, typestore)]
    if not events:
        reader.close()
        return None
    skipped: Dict[str, int] = {}
    for connection in events:
        topic = absolute_topic(connection.topic)
        skipped[topic] = skipped.get(topic, 0) + connection.msgcount
    service_events = {absolute_topic(c.topic) for c in events
                      if is_service_event(c.topic, c.msgtype)}

    def damaged(result, wanted, yielded, error) -> Iterator[RawMessage]:
        result.stopped = f'reading stopped after {yielded} messages: {error}'
        return iter(())
    return _from_reader(reader, [c for c in reader.connections if c not in events],
                        lambda raw, msgtype: typestore.deserialize_cdr(raw, msgtype),
                        typestore, damaged, skipped=skipped, service_events=service_events)


def _mcap_files(path: Path) -> List[Path]:
    if path.is_file():
        return [path] if path.suffix == '.mcap' else []
    return sorted(path.glob('*.mcap'))


def _listed_files(path: Path) -> Tuple[List[Path], List[Path]]:
    """
    Return (present, missing) storage files of a bag folder, in the recorded order.

    The order and the list are metadata.yaml's ``relative_file_paths`` when it reads, else
    the folder's ``.mcap`` files.
    """
    if path.is_file():
        return _mcap_files(path), []
    try:
        import yaml
        info = yaml.safe_load((path / 'metadata.yaml').read_text())
        listed = [path / name for name in
                  info['rosbag2_bagfile_information']['relative_file_paths']]
    except Exception:  # noqa: BLE001 (no or unreadable metadata: the files there are the bag)
        return _mcap_files(path), []
    return [f for f in listed if f.exists()], [f for f in listed if not f.exists()]


def _reading_on(other: Callable[[], BagMessages], done: str) -> Callable:
    """
    Return what reading a bag that rosbags opened does when it fails after some messages.

    rosbags reads a chunk whole: ``other()`` (the salvage reader, or the files read one by
    one) gives the same messages in the same order, those of the damaged chunk that precede
    the damage included, and reads on past a chunk whose CRC does not match; the messages
    rosbags gave are skipped.  ``done`` is said when ``other`` read to the end.
    """
    def damaged(result, wanted, yielded, error) -> Iterator[RawMessage]:
        rest = other()
        for k, message in enumerate(rest.messages(wanted)):
            if k >= yielded:
                yield message
        result.lost.extend(rest.lost)
        result.stopped = (f'rosbags stopped after {yielded} messages ({error}); '
                          f'{rest.stopped or done}')
        rest.close()
    return damaged


def _open_file(file: Path) -> BagMessages:
    """Open one MCAP file with rosbags, else with the salvage reader."""
    typestore = get_typestore(Stores.ROS2_JAZZY)
    try:
        reader = AnyReader([file], default_typestore=typestore)
        reader.open()
    except Exception as error:  # noqa: BLE001 (rosbags raises several types)
        return salvage_mcap(file, f'rosbags could not open it ({error})')
    return _from_reader(reader, reader.connections, reader.deserialize, reader.typestore,
                        _reading_on(lambda: salvage_mcap(file), _SALVAGED))


def _split_bag(files: List[Path], missing: List[Path]) -> BagMessages:
    """
    Read a bag of several storage files one file at a time, merged by log time.

    For a split bag that rosbags refuses whole (a later file truncated by a recorder that
    crashed, or missing): every intact file is read by rosbags, a damaged one by the salvage
    reader, and ``stopped`` names each file that could not be read to its end.
    """
    parts = [(file, _open_file(file)) for file in files]
    topics: Dict[str, str] = {}
    counts: Dict[str, Optional[int]] = {}
    decoders: Dict[str, Callable[[bytes, str], object]] = {}
    result = BagMessages(topics, counts, lambda wanted: iter(()), lambda raw, msgtype: None,
                         lambda: [part.close() for _, part in parts],
                         parts[0][1].typestore if parts else None,
                         salvaged=any(part.salvaged for _, part in parts))
    for _, part in parts:
        for topic, msgtype in part.topics.items():
            topics.setdefault(topic, msgtype)
            decoders.setdefault(msgtype, part.deserialize)
            known = counts.get(topic, 0)
            counts[topic] = (None if known is None or part.counts.get(topic) is None
                             else known + part.counts[topic])
        for topic, count in part.skipped.items():
            result.skipped[topic] = result.skipped.get(topic, 0) + count
        result.service_events |= part.service_events
        for topic, profiles in part.qos.items():
            result.qos.setdefault(topic, profiles)
    result.deserialize = lambda raw, msgtype: decoders[msgtype](raw, msgtype)

    def stopped() -> Optional[str]:
        notes = [f'{file.name}: {part.stopped}' for file, part in parts if part.stopped]
        notes += [f'{file.name}: listed in metadata.yaml but missing' for file in missing]
        return '; '.join(notes) or None

    def messages(wanted: Sequence[str]) -> Iterator[RawMessage]:
        yield from heapq.merge(*(part.messages(wanted) for _, part in parts),
                               key=lambda message: message.log_time)
        result.stopped = stopped()
        result.lost = [span for _, part in parts for span in part.lost]

    result.messages = messages
    result.stopped = stopped()
    result.lost = [span for _, part in parts for span in part.lost]
    return result


def _bare_sqlite(path: Path) -> BagMessages:
    """
    Read a rosbag2 sqlite3 file (``.db3``) without its bag folder's metadata.yaml.

    Written by hand (Python's sqlite3) because rosbags opens a sqlite3 bag only through its
    metadata.yaml: the file's own tables hold the topics, the messages and (rosbag2 from
    Iron on) the message definitions.  Service events and topics whose types are neither
    Jazzy's nor defined in the file are left out and counted, as ``_plain_reader`` does.
    """
    import sqlite3
    typestore = get_typestore(Stores.ROS2_JAZZY)
    try:
        db = sqlite3.connect(f'file:{path}?mode=ro', uri=True)
        rows = db.execute('SELECT id, name, type FROM topics').fetchall()
        counts_by_id = dict(db.execute('SELECT topic_id, COUNT(*) FROM messages '
                                       'GROUP BY topic_id').fetchall())
    except sqlite3.Error as error:
        raise ValueError(f'{path}: cannot open bag: not a rosbag2 sqlite3 file ({error})'
                         ) from None
    try:
        definitions = dict(db.execute('SELECT topic_type, encoded_message_definition FROM '
                                      'message_definitions WHERE encoding = ?', ('ros2msg',)))
    except sqlite3.Error:        # before Iron: no definitions in the file
        definitions = {}
    named: Dict[int, Tuple[str, str]] = {}
    skipped: Dict[str, int] = {}
    service_events: Set[str] = set()
    for topic_id, name, msgtype in rows:
        topic = absolute_topic(name)
        known = msgtype in typestore.types
        if not known and not is_service_event(name, msgtype) and msgtype in definitions:
            try:
                typestore.register(get_types_from_msg(definitions[msgtype], msgtype))
                known = True
            except Exception:  # noqa: BLE001 (rosbags raises several types)
                pass
        if is_service_event(name, msgtype):
            service_events.add(topic)
        if is_service_event(name, msgtype) or not known:
            skipped[topic] = skipped.get(topic, 0) + counts_by_id.get(topic_id, 0)
        else:
            named[topic_id] = (topic, msgtype)
    counts: Dict[str, Optional[int]] = {}
    for topic_id, (topic, _) in named.items():
        counts[topic] = (counts.get(topic) or 0) + counts_by_id.get(topic_id, 0)
    result = BagMessages(dict(named.values()), counts,
                         lambda wanted: iter(()),
                         lambda raw, msgtype: typestore.deserialize_cdr(raw, msgtype),
                         db.close, typestore, skipped=skipped,
                         service_events=service_events)

    def messages(wanted: Sequence[str]) -> Iterator[RawMessage]:
        ids = [topic_id for topic_id, (topic, _) in named.items() if topic in wanted]
        if not ids:
            return
        query = (f'SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN '
                 f'({",".join("?" * len(ids))}) ORDER BY timestamp, id')
        yielded = 0
        try:
            for topic_id, timestamp, data in db.execute(query, ids):
                yield RawMessage(*named[topic_id], timestamp, data)
                yielded += 1
        except sqlite3.Error as error:
            result.stopped = f'reading stopped after {yielded} messages: {error}'

    result.messages = messages
    return result


def open_bag(path: Path) -> BagMessages:
    """
    Open a bag folder, a bare ``.mcap`` file or a bare ``.db3`` file.

    Raises
    ------
    ValueError
        If the bag can be read neither by rosbags nor, for MCAP storage, by the salvage
        reader; the message names the bag and the cause.

    """
    if path.is_file() and path.suffix == '.db3':
        return _bare_sqlite(path)
    typestore = get_typestore(Stores.ROS2_JAZZY)
    try:
        reader = AnyReader([path], default_typestore=typestore)
        reader.open()
    except Exception as error:  # rosbags raises several types: report, then try to salvage
        plain = _plain_reader(path, typestore)
        if plain is not None:
            return plain
        files, missing = _listed_files(path)
        mcap = [f for f in files if f.suffix == '.mcap']
        if len(mcap) > 1 or (mcap and missing):
            return _split_bag(mcap, missing)
        if not mcap:
            raise ValueError(f'{path}: cannot open bag: {error}') from None
        return salvage_mcap(mcap[0], f'rosbags could not open it ({error})')

    def damaged(result, wanted, yielded, error) -> Iterator[RawMessage]:
        files, _ = _listed_files(path)     # looked up only when reading fails
        mcap = [f for f in files if f.suffix == '.mcap']
        if len(mcap) > 1:          # a split bag: read on file by file
            return _reading_on(lambda: _split_bag(mcap, []), 'read on file by file')(
                result, wanted, yielded, error)
        if mcap:
            return _reading_on(lambda: salvage_mcap(mcap[0]), _SALVAGED)(
                result, wanted, yielded, error)
        result.stopped = f'reading stopped after {yielded} messages: {error}'
        return iter(())
    return _from_reader(reader, reader.connections, reader.deserialize, reader.typestore,
                        damaged)


class _Truncated(Exception):
    pass


def _take(buffer: memoryview, offset: int, size: int) -> Tuple[memoryview, int]:
    if offset + size > len(buffer):
        raise _Truncated()
    return buffer[offset:offset + size], offset + size


def _string(buffer: memoryview, offset: int) -> Tuple[str, int]:
    raw, offset = _take(buffer, offset, 4)
    text, offset = _take(buffer, offset, struct.unpack('<I', raw)[0])
    return bytes(text).decode('utf-8'), offset


def _records(buffer: memoryview) -> Iterator[Tuple[int, memoryview, int]]:
    """Yield (opcode, content, offset) of each complete record; stop at an incomplete one."""
    offset = 0
    while offset < len(buffer):
        head, after = _take(buffer, offset, 9)
        opcode, length = struct.unpack('<BQ', head)
        content, end = _take(buffer, after, length)
        yield opcode, content, offset
        offset = end


def salvage_mcap(path: Path, why: str = '') -> BagMessages:
    """
    Read a truncated or corrupt MCAP file up to its first damaged record.

    Written by hand because the mcap and rosbags readers refuse a file without a valid footer,
    and the mcap stream reader drops the whole chunk that the damage falls in: here every
    complete message of an uncompressed chunk before the damage is recovered (a damaged
    compressed chunk is lost whole).  A complete chunk whose CRC does not match is corrupt:
    it is left out whole, its log-time span added to ``lost``, and reading goes on.

    Raises
    ------
    ValueError
        If the file is not MCAP at all.

    """
    data = memoryview(path.read_bytes())
    if bytes(data[:8]) != MCAP_MAGIC:
        raise ValueError(f'{path}: not an MCAP file (bad magic)')
    typestore = get_typestore(Stores.ROS2_JAZZY)
    schemas: Dict[int, str] = {}
    channels: Dict[int, Tuple[str, str]] = {}
    messages: List[Tuple[int, int, bytes]] = []     # (channel id, log time, CDR bytes)
    stopped = None
    lost: List[Tuple[int, int]] = []         # log-time spans of corrupt chunks [ns]
    notes: List[str] = []

    def handle(opcode: int, content: memoryview, where: str) -> None:
        nonlocal stopped
        if opcode == _OP_SCHEMA:
            schema_id = struct.unpack('<H', content[:2])[0]
            name, offset = _string(content, 2)
            _, offset = _string(content, offset)                       # encoding
            raw, offset = _take(content, offset, 4)
            text, _ = _take(content, offset, struct.unpack('<I', raw)[0])
            schemas[schema_id] = name
            if name not in typestore.types:
                try:
                    typestore.register(get_types_from_msg(bytes(text).decode(), name))
                except Exception:  # an unknown, unparsable definition: its messages fail later
                    pass
        elif opcode == _OP_CHANNEL:
            channel_id, schema_id = struct.unpack('<HH', content[:4])
            topic, _ = _string(content, 4)
            channels[channel_id] = (absolute_topic(topic), schemas.get(schema_id, ''))
        elif opcode == _OP_MESSAGE:        # its channel is looked up when read (iterate)
            channel_id, _, log_time, _ = struct.unpack('<HIQQ', content[:22])
            messages.append((channel_id, log_time, bytes(content[22:])))
        elif opcode == _OP_CHUNK:
            head, offset = _take(content, 0, 28)
            first, last, _, crc = struct.unpack('<QQQI', head)
            compression, offset = _string(content, offset)
            raw, offset = _take(content, offset, 8)
            size = struct.unpack('<Q', raw)[0]
            if compression:
                chunk = _decompress(compression, content[offset:offset + size])
            else:
                chunk = content[offset:offset + size]
            if crc and len(chunk) == size and zlib.crc32(chunk) != crc:
                # corrupt, not cut short: none of it is trusted, the chunks after it are read
                lost.append((first, last))
                notes.append(f'{where}: a chunk whose CRC does not match (corrupt) left out: '
                             f'the messages logged from {first * 1e-9:.3f} to '
                             f'{last * 1e-9:.3f} s are lost')
                return
            try:
                for inner, inner_content, _ in _records(chunk):
                    handle(inner, inner_content, where)
            except _Truncated:
                stopped = (f'byte {len(data)}, the end of the file, inside the chunk at '
                           f'{where} (cut short after {len(messages)} messages)')
                raise

    body = data[8:]
    offset = 0
    try:
        while offset < len(body):
            head, after = _take(body, offset, 9)
            opcode, length = struct.unpack('<BQ', head)
            available = body[after:after + length]
            where = f'byte {offset + 8}'
            if opcode == _OP_DATA_END:
                break
            if len(available) < length:
                if opcode == _OP_CHUNK:        # a cut-off uncompressed chunk: salvage inside
                    handle(opcode, available, where)
                stopped = stopped or f'byte {len(data)}, the end of the file, inside the ' \
                    f'record at {where} (cut short: {len(available)} of {length} bytes)'
                break
            handle(opcode, available, where)
            offset = after + length
    except _Truncated:
        stopped = stopped or f'byte {offset + 8}: damaged record'
    except Exception as error:  # garbage where a record should be
        stopped = f'byte {offset + 8}: damaged record ({error})'
    if lost:      # the channels of a corrupt chunk's: from the summary section, if it reads
        for opcode, content in _summary_records(data):
            if opcode in (_OP_SCHEMA, _OP_CHANNEL):
                handle(opcode, content, 'summary')
    if stopped:
        stopped = f'{why}; read up to {stopped}' if why else f'read up to {stopped}'
    else:
        stopped = why or None
    stopped = '; '.join(notes + ([stopped] if stopped else [])) or None
    topics = dict(channels.values())
    counts: Dict[str, Optional[int]] = dict.fromkeys(topics)

    def iterate(wanted: Sequence[str]) -> Iterator[RawMessage]:
        for channel_id, log_time, raw in messages:
            topic, msgtype = channels.get(channel_id, ('', ''))
            if topic in wanted:
                yield RawMessage(topic, msgtype, log_time, raw)

    return BagMessages(topics, counts, iterate,
                       lambda raw, msgtype: typestore.deserialize_cdr(raw, msgtype),
                       lambda: None, typestore, stopped, True, lost=lost)


def _summary_records(data: memoryview) -> Iterator[Tuple[int, memoryview]]:
    """Yield (opcode, content) of the summary section's records; none without a footer."""
    footer = len(data) - 8 - (9 + 20)            # Footer: opcode, length, 8 + 8 + 4 bytes
    if footer < 8 or bytes(data[-8:]) != MCAP_MAGIC or data[footer] != 0x02:
        return
    start = struct.unpack('<Q', data[footer + 9:footer + 17])[0]
    if not 8 <= start < footer:
        return
    try:
        for opcode, content, _ in _records(data[start:footer]):
            yield opcode, content
    except _Truncated:
        return


def _decompress(compression: str, payload: memoryview) -> memoryview:
    if compression == 'zstd':
        import zstandard
        return memoryview(zstandard.ZstdDecompressor().decompress(bytes(payload)))
    if compression == 'lz4':
        import lz4.frame
        return memoryview(lz4.frame.decompress(bytes(payload)))
    raise ValueError(f'unsupported chunk compression {compression!r}')

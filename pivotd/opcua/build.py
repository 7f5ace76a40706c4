"""The node table (pivotd.opcua.model) into an asyncua address space: one AddNodes item per
row, then the references a row lists (FromState, ToState, HasCause, HasSubStateMachine), the
modelling rules of the types' declarations, method arguments and EngineeringUnits."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Any

from asyncua import ua

from pivotd.opcua import model
from pivotd.opcua.values import NOT_ACTIVE, VARIANT_OF

REFERENCE = {
    "HasComponent": ua.ObjectIds.HasComponent, "HasProperty": ua.ObjectIds.HasProperty,
    "HasSubtype": ua.ObjectIds.HasSubtype, "Organizes": ua.ObjectIds.Organizes,
    "HasSubStateMachine": ua.ObjectIds.HasSubStateMachine, "FromState": ua.ObjectIds.FromState,
    "ToState": ua.ObjectIds.ToState, "HasCause": ua.ObjectIds.HasCause,
}
RULE = {"Mandatory": f"i={ua.ObjectIds.ModellingRule_Mandatory}",
        "Optional": f"i={ua.ObjectIds.ModellingRule_Optional}"}
REFERENCE["HasModellingRule"] = ua.ObjectIds.HasModellingRule


def node_id(text: str) -> ua.NodeId:
    return ua.NodeId.from_string(text)


def _text(value: str) -> ua.LocalizedText:
    return ua.LocalizedText(value, "en")


def variant(row: model.Node, value: Any) -> ua.Variant:
    """The Variant of a value for a row's data type (NaN/None handled)."""
    name = VARIANT_OF.get(row.data_type)
    if row.data_type == "i=884":  # Range
        if value is None:
            return ua.Variant()
        low, high = value
        return ua.Variant(ua.Range(float(low), float(high)), ua.VariantType.ExtensionObject)
    if name is None:
        raise ValueError(f"node {row.node_id}: no variant type for data type {row.data_type}")
    vtype = getattr(ua.VariantType, name)
    if value is None:  # no value (a type's declaration, an inactive state machine)
        return ua.Variant(None, vtype, is_array=True) if row.value_rank >= 0 else ua.Variant()
    convert: Callable[[Any], Any] = {
        "NodeId": lambda v: v if isinstance(v, ua.NodeId) else node_id(v),
        "LocalizedText": lambda v: v if isinstance(v, ua.LocalizedText) else _text(str(v)),
        "Float": float, "Double": float,
    }.get(name, lambda v: v)
    if row.value_rank >= 0:
        return ua.Variant([convert(v) for v in value], vtype)
    return ua.Variant(convert(value), vtype)


def data_value(row: model.Node, value: Any) -> ua.DataValue:
    if value is NOT_ACTIVE:
        return ua.DataValue(ua.Variant(),
                            StatusCode=ua.StatusCode(ua.StatusCodes.BadStateNotActive))
    return ua.DataValue(variant(row, value))


def _argument(name: str, data_type: str, description: str) -> ua.Argument:
    arg = ua.Argument()
    arg.Name = name
    is_array = data_type.endswith("[]")
    arg.DataType = node_id(data_type.removesuffix("[]"))
    arg.ValueRank = 1 if is_array else -1
    arg.ArrayDimensions = [0] if is_array else []
    arg.Description = _text(description)
    return arg


def _eu(unit: model.Unit) -> ua.EUInformation:
    eu = ua.EUInformation()
    eu.NamespaceUri = model.UNECE_NAMESPACE
    eu.UnitId = unit.unit_id
    eu.DisplayName = _text(unit.display)
    eu.Description = _text(unit.description)
    return eu


def _item(row: model.Node, initial: Any) -> ua.AddNodesItem:
    item = ua.AddNodesItem()
    item.RequestedNewNodeId = node_id(row.node_id)
    item.BrowseName = ua.QualifiedName(row.name, row.namespace)
    item.ParentNodeId = node_id(row.parent)
    item.ReferenceTypeId = ua.NodeId(REFERENCE[row.reference])
    if row.type_definition:
        item.TypeDefinition = node_id(row.type_definition)
    attrs: Any
    if row.node_class == "ObjectType":
        item.NodeClass = ua.NodeClass.ObjectType
        attrs = ua.ObjectTypeAttributes(IsAbstract=row.abstract)
    elif row.node_class == "DataType":
        item.NodeClass = ua.NodeClass.DataType
        attrs = ua.DataTypeAttributes(IsAbstract=False)
    elif row.node_class == "Object":
        item.NodeClass = ua.NodeClass.Object
        attrs = ua.ObjectAttributes(EventNotifier=0)
    elif row.node_class == "Method":
        item.NodeClass = ua.NodeClass.Method
        instance = bool(row.method)
        attrs = ua.MethodAttributes(Executable=instance, UserExecutable=instance)
    else:
        item.NodeClass = ua.NodeClass.Variable
        level = ua.AccessLevel.CurrentRead.mask
        if row.writable:
            level |= ua.AccessLevel.CurrentWrite.mask
        attrs = ua.VariableAttributes(DataType=node_id(row.data_type), ValueRank=row.value_rank,
                                      AccessLevel=level, UserAccessLevel=level,
                                      Historizing=False)
        if row.value_rank >= 0:
            attrs.ArrayDimensions = [0]
        attrs.Value = variant(row, initial) if initial is not NOT_ACTIVE else \
            variant(row, None)
        if row.node_class == "Variable" and row.source.startswith(("states", "transitions")):
            attrs.MinimumSamplingInterval = 100.0
    attrs.DisplayName = _text(row.name)
    if row.doc:
        attrs.Description = _text(row.doc)
    attrs.WriteMask = 0
    attrs.UserWriteMask = 0
    item.NodeAttributes = attrs
    return item


def _reference(source: str, reference: str, target: str, forward: bool = True
               ) -> ua.AddReferencesItem:
    ref = ua.AddReferencesItem()
    ref.SourceNodeId = node_id(source)
    ref.TargetNodeId = node_id(target)
    ref.ReferenceTypeId = ua.NodeId(REFERENCE[reference])
    ref.IsForward = forward
    ref.TargetNodeClass = ua.NodeClass.Unspecified
    return ref


def build(session: Any, rows: Iterable[model.Node], initial: Callable[[model.Node], Any]
          ) -> None:
    """Add every row through ``session`` (asyncua's NodeManagementService);
    ``initial(row)`` gives a Variable's first value."""
    references: list[ua.AddReferencesItem] = []
    properties: list[ua.AddNodesItem] = []
    for row in rows:
        value = row.value if not row.source else initial(row)
        if row.node_class == "Variable" and isinstance(row.value, dict):
            value = None
        if row.node_class == "DataType":
            value = None
        result = session.add_nodes([_item(row, value)])[0]
        if not result.StatusCode.is_good():
            raise RuntimeError(f"OPC UA node {row.node_id} ({row.browse_name}): "
                               f"{result.StatusCode.name}")
        if row.rule:
            references.append(_reference(row.node_id, "HasModellingRule", RULE[row.rule]))
        for reference, target in row.links:
            if reference.endswith("<"):
                references.append(_reference(target, reference[:-1], row.node_id))
            else:
                references.append(_reference(row.node_id, reference, target))
        for kind, args in (("InputArguments", row.inputs), ("OutputArguments", row.outputs)):
            if args:
                properties.append(_property(row, kind, [_argument(*a) for a in args],
                                            ua.ObjectIds.Argument, ua.VariantType.ExtensionObject))
        if row.unit:
            properties.append(_property(row, "EngineeringUnits", _eu(model.UNITS[row.unit]),
                                        ua.ObjectIds.EUInformation,
                                        ua.VariantType.ExtensionObject))
    for item in properties:
        result = session.add_nodes([item])[0]
        if not result.StatusCode.is_good():
            raise RuntimeError(f"OPC UA property {item.RequestedNewNodeId}: "
                               f"{result.StatusCode.name}")
    for ref in references:
        ref.IsForward = True
        status = session.add_references([ref])[0]
        if not status.is_good():
            raise RuntimeError(f"OPC UA reference {ref.SourceNodeId} -> {ref.TargetNodeId}: "
                               f"{status.name}")


#: spec NodeIds of the type methods' argument properties (OPC 30050)
_TYPE_ARGUMENTS = {369: 342, 400: 348, 401: 349, 402: 352, 362: 118}


def _property(row: model.Node, name: str, value: Any, data_type: int,
              vtype: ua.VariantType) -> ua.AddNodesItem:
    if row.node_id.startswith(f"ns={model.PACKML};i="):
        method = int(row.node_id.rsplit("=", 1)[1])
        nid = ua.NodeId(_TYPE_ARGUMENTS[method], model.PACKML)
    else:
        nid = node_id(f"{row.node_id}.{name}")
    item = ua.AddNodesItem()
    item.RequestedNewNodeId = nid
    item.BrowseName = ua.QualifiedName(name, 0)
    item.ParentNodeId = node_id(row.node_id)
    item.ReferenceTypeId = ua.NodeId(ua.ObjectIds.HasProperty)
    item.TypeDefinition = ua.NodeId(ua.ObjectIds.PropertyType)
    item.NodeClass = ua.NodeClass.Variable
    is_array = isinstance(value, list)
    attrs = ua.VariableAttributes(
        DataType=ua.NodeId(data_type), ValueRank=1 if is_array else -1,
        AccessLevel=ua.AccessLevel.CurrentRead.mask,
        UserAccessLevel=ua.AccessLevel.CurrentRead.mask)
    if is_array:
        attrs.ArrayDimensions = [len(value)]
    attrs.Value = ua.Variant(value, vtype)
    attrs.DisplayName = _text(name)
    item.NodeAttributes = attrs
    return item


def nan_safe(value: Any) -> Any:
    """Values compare equal to themselves (NaN != NaN would rewrite every 100 ms)."""
    if isinstance(value, float) and math.isnan(value):
        return "nan"
    return value

// An independent OPC UA client for pivotd's tests: node-opcua (npm), not asyncua.
// Usage: node client.js '<json>' with {url, mode, policy, user?, password?, userCert?,
// userKey?, appCert?, appKey?, pki, steps: ["model", "reset", "start", ...], tool}.
// Prints one JSON object: what it found and the status of every call.
"use strict";
const opcua = require("node-opcua");
const {
  OPCUAClient, MessageSecurityMode, SecurityPolicy, UserTokenType, AttributeIds,
  TimestampsToReturn, ClientMonitoredItem, DataType, NodeClass, makeBrowsePath, StatusCodes,
  OPCUACertificateManager,
} = opcua;

const PACKML = "http://opcfoundation.org/UA/PackML/";
const PIVOTD = "urn:pivotd:opcua";
const args = JSON.parse(process.argv[2]);
const out = { calls: {}, errors: [] };

function statusName(err) {
  if (err && err.response && err.response.responseHeader) {
    return err.response.responseHeader.serviceResult.name;
  }
  const m = /(Bad[A-Za-z]+)/.exec(String(err && err.message));
  return m ? m[1] : String(err);
}

async function children(session, nodeId) {
  const result = await session.browse({
    nodeId, referenceTypeId: "HierarchicalReferences", includeSubtypes: true,
    browseDirection: opcua.BrowseDirection.Forward, resultMask: 63,
  });
  const found = {};
  for (const ref of result.references) {
    found[ref.browseName.name] = {
      nodeId: ref.nodeId.toString(), nodeClass: NodeClass[ref.nodeClass],
      typeDefinition: ref.typeDefinition.toString(),
    };
  }
  return found;
}

async function call(session, objectId, methodId, inputArguments) {
  const result = await session.call({ objectId, methodId, inputArguments: inputArguments || [] });
  return {
    status: result.statusCode.name,
    outputs: (result.outputArguments || []).map((v) => v.value),
    inputs: (result.inputArgumentResults || []).map((s) => s.name),
  };
}

async function waitFor(predicate, ms) {
  const end = Date.now() + ms;
  while (Date.now() < end) {
    if (predicate()) return true;
    await new Promise((r) => setTimeout(r, 20));
  }
  return false;
}

(async () => {
  const certificateManager = new OPCUACertificateManager({
    rootFolder: args.pki, automaticallyAcceptUnknownCertificate: true,
  });
  await certificateManager.initialize();
  const options = {
    endpointMustExist: false,
    securityMode: MessageSecurityMode[args.mode],
    securityPolicy: SecurityPolicy[args.policy],
    connectionStrategy: { maxRetry: 0, initialDelay: 100 },
    clientCertificateManager: certificateManager,
    applicationName: "pivotd-test-node-opcua",
    applicationUri: args.appUri || "urn:pivotd-test:node-opcua",
    requestedSessionTimeout: 20000,
  };
  if (args.appCert) {
    options.certificateFile = args.appCert;
    options.privateKeyFile = args.appKey;
  }
  const client = OPCUAClient.create(options);
  let session;
  try {
    await client.connect(args.url);
    let identity = { type: UserTokenType.Anonymous };
    if (args.user) {
      identity = { type: UserTokenType.UserName, userName: args.user, password: args.password };
    } else if (args.userCert) {
      const crypto = require("node-opcua-crypto");  // node-opcua's own dependency
      identity = {
        type: UserTokenType.Certificate,
        certificateData: crypto.readCertificate(args.userCert),
        privateKey: crypto.readPrivateKeyPEM(args.userKey),
      };
    }
    session = await client.createSession(identity);
  } catch (err) {
    out.connect = statusName(err);
    console.log(JSON.stringify(out));
    await client.disconnect().catch(() => {});
    return;
  }
  out.connect = "Good";
  try {
    const namespaces = await session.readNamespaceArray();
    const pk = namespaces.indexOf(PACKML);
    const pv = namespaces.indexOf(PIVOTD);
    out.namespaces = { packml: pk, pivotd: pv };
    const path = await session.translateBrowsePath(
      makeBrowsePath("RootFolder", `/Objects/${pk}:PackMLObjects/${pv}:Cell`));
    const cell = path.targets[0].targetId;
    out.cellId = cell.toString();
    const type = await session.read({ nodeId: cell, attributeId: AttributeIds.BrowseName });
    out.cellName = type.value.value.name;
    const tree = {};
    tree.Cell = await children(session, cell);
    tree.Status = await children(session, tree.Cell.Status.nodeId);
    tree.BaseStateMachine = await children(session, tree.Cell.BaseStateMachine.nodeId);
    tree.MachineState = await children(session, tree.BaseStateMachine.MachineState.nodeId);
    tree.ExecuteState = await children(session, tree.MachineState.ExecuteState.nodeId);
    out.tree = tree;
    const typeNames = {};
    for (const id of [1, 2, 3, 4, 5, 6]) {
      const dv = await session.read({ nodeId: `ns=${pk};i=${id}`, attributeId: AttributeIds.BrowseName });
      typeNames[id] = dv.value.value.name;
    }
    out.typeNames = typeNames;
    const node = (p) => `ns=${pv};s=${p}`;
    const ESM = "Cell.BaseStateMachine.MachineState.ExecuteState";
    // subscription: CurrentState of the execute machine and the result's sequence number
    const subscription = await session.createSubscription2({
      requestedPublishingInterval: 50, requestedLifetimeCount: 600,
      requestedMaxKeepAliveCount: 10, publishingEnabled: true,
    });
    const seen = { state: [], seq: [] };
    for (const [key, id] of [["state", node(`${ESM}.CurrentState`)], ["seq", node("Pivotd.Result.Seq")]]) {
      const item = ClientMonitoredItem.create(subscription,
        { nodeId: id, attributeId: AttributeIds.Value },
        { samplingInterval: 50, discardOldest: true, queueSize: 20 }, TimestampsToReturn.Both);
      item.on("changed", (dv) => seen[key].push(dv.value.value && dv.value.value.text !== undefined
        ? dv.value.value.text : dv.value.value));
    }
    const steps = args.steps || [];
    if (steps.includes("reset")) {
      const r = await call(session, node("Cell.BaseStateMachine.MachineState"),
        node("Cell.BaseStateMachine.MachineState.Reset"));
      out.calls.reset = r.status;
      out.idle = await waitFor(() => seen.state.includes("Idle"), 5000);
    }
    if (steps.includes("start")) {
      const r = await call(session, node("Pivotd"), node("Pivotd.StartJob"), [
        { dataType: DataType.UInt16, value: 1 }, { dataType: DataType.UInt16, value: args.tool || 1 }]);
      out.calls.startJob = r.status;
      if (r.status === "Good") {
        out.seq = r.outputs[0];
        out.done = await waitFor(() => seen.seq.includes(out.seq), args.jobMs || 10000);
        const tcp = [];
        for (const axis of ["X", "Y", "Z"]) {
          const dv = await session.read({ nodeId: node(`Pivotd.Result.Tcp${axis}`), attributeId: AttributeIds.Value });
          tcp.push(dv.value.value);
        }
        out.tcp = tcp;
        const eu = await session.read({ nodeId: node("Pivotd.Result.TcpX.EngineeringUnits"), attributeId: AttributeIds.Value });
        out.unit = { unitId: eu.value.value.unitId, display: eu.value.value.displayName.text,
                     namespaceUri: eu.value.value.namespaceUri };
        const code = await session.read({ nodeId: node("Pivotd.Result.Code"), attributeId: AttributeIds.Value });
        out.code = code.value.value;
      }
    }
    if (steps.includes("start-refused")) {
      const r = await call(session, node(ESM), node(`${ESM}.Start`), [
        { dataType: DataType.ExtensionObject, arrayType: opcua.VariantArrayType.Array, value: [] }]);
      out.calls.start = r.status;
    }
    out.states = seen.state;
    await subscription.terminate();
  } catch (err) {
    out.errors.push(String(err && err.stack || err));
  } finally {
    await session.close().catch(() => {});
    await client.disconnect().catch(() => {});
  }
  console.log(JSON.stringify(out));
})().catch((err) => { console.log(JSON.stringify({ fatal: String(err && err.stack || err) })); process.exit(1); });
